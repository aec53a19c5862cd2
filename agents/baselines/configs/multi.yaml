# SB3 hyperparameters for the full sequence (swing-up, two brachiations; grasps are actions)
# (task "multi", 6.0-s episodes of 600 steps), rl-baselines3-zoo format. The same settings as configs/brachiation.yaml
# (which says which zoo entries they start from and what was changed), with the zoo's budgets for
# harder tasks (PPO 2e6, SAC/TD3 3e5). NOT measured in this package: a starting point only.

ppo:
  n_timesteps: !!float 2e6
  policy: MlpPolicy
  n_envs: 8
  normalize: {norm_obs: true, norm_reward: true}
  env_wrapper: [time_observation, potential_shaping, horizon_termination]
  eval_freq: 50000
  n_steps: 512
  batch_size: 256
  gae_lambda: 0.95
  gamma: 0.99
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: !!float 1e-3
  clip_range: 0.2
  use_sde: true
  sde_sample_freq: 4

sac:
  n_timesteps: !!float 3e5
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true}
  env_wrapper: [time_observation, potential_shaping, horizon_termination]
  eval_freq: 10000
  learning_rate: !!float 7.3e-4
  buffer_size: 300000
  batch_size: 256
  ent_coef: auto
  gamma: 0.99
  tau: 0.02
  train_freq: 8
  gradient_steps: 8
  learning_starts: 1000
  use_sde: true
  policy_kwargs: {log_std_init: -3, net_arch: [64, 64]}

td3:
  n_timesteps: !!float 3e5
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true}
  env_wrapper: [time_observation, potential_shaping, horizon_termination]
  eval_freq: 10000
  gamma: 0.99
  buffer_size: 200000
  learning_starts: 1000
  noise_type: normal
  noise_std: 0.1
  gradient_steps: -1
  train_freq: [1, episode]
  learning_rate: !!float 1e-3
  policy_kwargs: {net_arch: [64, 64]}
