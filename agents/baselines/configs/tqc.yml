# TQC (sb3-contrib) hyperparameters of the brachiation tasks in rl-baselines3-zoo's format: one entry per
# registered task id (brachiation_env.TASK_ENV_IDS), wrappers as importable paths, so that
#   python -m rl_zoo3.train --algo tqc --env brachiation_env/VSABrachiatorBrachiation1-v0 \
#       --gym-packages brachiation_env -conf agents/baselines/configs/tqc.yml
# runs them as they are; `brachiation baseline` reads the same file (docs/baselines.md).
# Origins (the zoo's entries they started from) and what was changed: docs/baselines.md.
# PotentialShaping's gamma must equal the learner's (policy invariance); `brachiation
# baseline` sets it to the learner's gamma, the zoo takes it as written here.

brachiation_env/VSABrachiatorBrachiation1-v0: &brachiation
  n_timesteps: !!float 20000
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true}
  learning_rate: !!float 0.00073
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
  env_wrapper:
    - agents.baselines.wrappers.TimeObservation
    - agents.baselines.wrappers.PotentialShaping: {gamma: 0.99}
    - agents.baselines.wrappers.HorizonTermination

brachiation_env/VSABrachiatorBrachiation2-v0:
  <<: *brachiation

brachiation_env/VSABrachiatorSwingUp-v0:
  n_timesteps: !!float 100000
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true}
  learning_rate: !!float 0.00073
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
  env_wrapper:
    - agents.baselines.wrappers.TimeObservation
    - agents.baselines.wrappers.PotentialShaping: {gamma: 0.99}
    - agents.baselines.wrappers.HorizonTermination

brachiation_env/VSABrachiatorMulti-v0:
  n_timesteps: !!float 300000
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true}
  learning_rate: !!float 0.00073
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
  env_wrapper:
    - agents.baselines.wrappers.TimeObservation
    - agents.baselines.wrappers.PotentialShaping: {gamma: 0.99}
    - agents.baselines.wrappers.HorizonTermination
