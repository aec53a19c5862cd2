# PPO on brachiation_env/VSABrachiatorBrachiation1-v0, tuned with rl-baselines3-zoo's Optuna search
# (study 'ppo-brachiation1': 16 trials x 100,000 env steps, 11 complete, 1 fail, 4 pruned; best trial 3, mean evaluation return -86.1436).
# Written by `python -m experiments.tuning`; the search's record: study.json and
# trials.csv beside the export (docs/baselines.md, "Tuning").
brachiation_env/VSABrachiatorBrachiation1-v0:
  n_timesteps: 300000.0
  policy: MlpPolicy
  n_envs: 8
  normalize:
    norm_obs: true
    norm_reward: true
  n_steps: 32
  batch_size: 8
  gae_lambda: 0.9997402540085213
  gamma: 0.9957751822786772
  n_epochs: 10
  ent_coef: 3.8113268520429728e-06
  learning_rate: 2.833621968419303e-05
  clip_range: 0.3
  use_sde: true
  sde_sample_freq: 4
  env_wrapper:
  - agents.baselines.wrappers.TimeObservation
  - agents.baselines.wrappers.PotentialShaping:
      gamma: 0.9957751822786772
  - agents.baselines.wrappers.HorizonTermination
  policy_kwargs:
    net_arch:
      pi:
      - 64
      - 64
      vf:
      - 64
      - 64
    activation_fn: tanh
  max_grad_norm: 1.556748084977113
