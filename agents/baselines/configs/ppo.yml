# PPO hyperparameters of the brachiation tasks in rl-baselines3-zoo's format: one entry per
# registered task id (brachiation_env.TASK_ENV_IDS), wrappers as importable paths, so that
#   python -m rl_zoo3.train --algo ppo --env brachiation_env/VSABrachiatorBrachiation1-v0 \
#       --gym-packages brachiation_env -conf agents/baselines/configs/ppo.yml
# runs them as they are; `brachiation baseline` reads the same file (docs/baselines.md).
# Origins (the zoo's entries they started from) and what was changed: docs/baselines.md.
# PotentialShaping's gamma must equal the learner's (policy invariance); `brachiation
# baseline` sets it to the learner's gamma, the zoo takes it as written here.

brachiation_env/VSABrachiatorBrachiation1-v0: &brachiation
  n_timesteps: !!float 300000
  policy: MlpPolicy
  n_envs: 8
  normalize: {norm_obs: true, norm_reward: true}
  n_steps: 512
  batch_size: 256
  gae_lambda: 0.95
  gamma: 0.99
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: !!float 0.001
  clip_range: 0.2
  use_sde: true
  sde_sample_freq: 4
  env_wrapper:
    - agents.baselines.wrappers.TimeObservation
    - agents.baselines.wrappers.PotentialShaping: {gamma: 0.99}
    - agents.baselines.wrappers.HorizonTermination

brachiation_env/VSABrachiatorBrachiation2-v0:
  <<: *brachiation

brachiation_env/VSABrachiatorSwingUp-v0:
  n_timesteps: !!float 1e+06
  policy: MlpPolicy
  n_envs: 8
  normalize: {norm_obs: true, norm_reward: true}
  n_steps: 512
  batch_size: 256
  gae_lambda: 0.95
  gamma: 0.99
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: !!float 0.001
  clip_range: 0.2
  use_sde: true
  sde_sample_freq: 4
  env_wrapper:
    - agents.baselines.wrappers.TimeObservation
    - agents.baselines.wrappers.PotentialShaping: {gamma: 0.99}
    - agents.baselines.wrappers.HorizonTermination

brachiation_env/VSABrachiatorMulti-v0:
  n_timesteps: !!float 2e+06
  policy: MlpPolicy
  n_envs: 8
  normalize: {norm_obs: true, norm_reward: true}
  n_steps: 512
  batch_size: 256
  gae_lambda: 0.95
  gamma: 0.99
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: !!float 0.001
  clip_range: 0.2
  use_sde: true
  sde_sample_freq: 4
  env_wrapper:
    - agents.baselines.wrappers.TimeObservation
    - agents.baselines.wrappers.PotentialShaping: {gamma: 0.99}
    - agents.baselines.wrappers.HorizonTermination
