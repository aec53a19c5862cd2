# TD3 on brachiation_env/VSABrachiatorBrachiation1-v0, tuned with rl-baselines3-zoo's Optuna search
# (study 'td3-brachiation1': 7 trials x 20,000 env steps, 6 complete, 1 fail; best trial 3, mean evaluation return -33294.6).
# NOT a tuned config: no trial learned in 2e4 steps (docs/baselines.md, "TD3: a search that cannot rank"); kept as the record.
# Written by `python -m experiments.tuning`; the search's record: study.json and
# trials.csv beside the export (docs/baselines.md, "Tuning").
brachiation_env/VSABrachiatorBrachiation1-v0:
  n_timesteps: 20000.0
  policy: MlpPolicy
  normalize:
    norm_obs: true
    norm_reward: true
  gamma: 0.9967172687860572
  buffer_size: 200000
  learning_starts: 1000
  gradient_steps: 7
  train_freq: 7
  learning_rate: 0.0014845425060455645
  policy_kwargs:
    net_arch:
    - 64
    - 64
  env_wrapper:
  - agents.baselines.wrappers.TimeObservation
  - agents.baselines.wrappers.PotentialShaping:
      gamma: 0.9967172687860572
  - agents.baselines.wrappers.HorizonTermination
  noise_type: normal
  noise_std: 0.33338335772283384
  tau: 0.004832544766504434
  batch_size: 256
