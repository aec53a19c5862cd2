# SB3 hyperparameters for a lone brachiation (task "brachiation", 2.5-s episodes of 250 steps),
# in the rl-baselines3-zoo format. Started from the zoo's entries (hyperparams/{ppo,sac,td3}.yml):
#   PPO  Pendulum-v1 (tuned: n_steps 1024, gae_lambda 0.95, n_epochs 10, lr 1e-3, clip 0.2,
#        gSDE with sde_sample_freq 4) with `normalize: true` as in its Acrobot-v1/pybullet entries;
#   SAC  the tuned pybullet defaults (lr 7.3e-4, buffer 3e5, batch 256, tau 0.02, train_freq =
#        gradient_steps = 8, gSDE log_std_init -3), net [64, 64] as in its MountainCarContinuous;
#   TD3  Pendulum-v1/LunarLanderContinuous (buffer 2e5, normal noise 0.1, lr 1e-3, one gradient
#        step per env step after each episode), net [64, 64] instead of [400, 300].
# Changed for this task (and why): gamma 0.99 instead of 0.9/0.98 (the terminal cost comes at
# step 250; 0.98**250 = 0.006), learning_starts 1000 (4 episodes) instead of 10000, PPO n_envs 8
# x n_steps 512 (16 episodes per update), small nets and budgets (2e4 SAC/TD3 as the zoo's
# Pendulum-v1; 3e5 PPO, below the zoo's 1e6) for the CPU budget here (see the README).
# env_wrapper/normalize are the helpers (agents/baselines/wrappers.py); `--no-helpers` drops them.
# eval_freq (env steps between deterministic evaluations) is not a zoo key.

ppo:
  n_timesteps: !!float 3e5
  policy: MlpPolicy
  n_envs: 8
  normalize: {norm_obs: true, norm_reward: true}
  env_wrapper: [time_observation, potential_shaping, horizon_termination]
  eval_freq: 10000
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
  n_timesteps: !!float 2e4
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true}
  env_wrapper: [time_observation, potential_shaping, horizon_termination]
  eval_freq: 2000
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
  n_timesteps: !!float 2e4
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true}
  env_wrapper: [time_observation, potential_shaping, horizon_termination]
  eval_freq: 2000
  gamma: 0.99
  buffer_size: 200000
  learning_starts: 1000
  noise_type: normal
  noise_std: 0.1
  gradient_steps: -1
  train_freq: [1, episode]
  learning_rate: !!float 1e-3
  policy_kwargs: {net_arch: [64, 64]}
