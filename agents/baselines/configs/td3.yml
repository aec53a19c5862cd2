# TD3 hyperparameters of the brachiation tasks in rl-baselines3-zoo's format: one entry per
# registered task id (brachiation_env.TASK_ENV_IDS), wrappers as importable paths, so that
#   python -m rl_zoo3.train --algo td3 --env brachiation_env/VSABrachiatorBrachiation1-v0 \
#       --gym-packages brachiation_env -conf agents/baselines/configs/td3.yml
# runs them as they are; `brachiation baseline` reads the same file (docs/baselines.md).
# Origins (the zoo's entries they started from) and what was changed: docs/baselines.md.
# PotentialShaping's gamma must equal the learner's (policy invariance); `brachiation
# baseline` sets it to the learner's gamma, the zoo takes it as written here.

brachiation_env/VSABrachiatorBrachiation1-v0: &brachiation
  n_timesteps: !!float 20000
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true}
  gamma: 0.99
  buffer_size: 200000
  learning_starts: 1000
  noise_type: normal
  noise_std: 0.1
  gradient_steps: -1
  train_freq: [1, episode]
  learning_rate: !!float 0.001
  policy_kwargs: {net_arch: [64, 64]}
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
  gamma: 0.99
  buffer_size: 200000
  learning_starts: 1000
  noise_type: normal
  noise_std: 0.1
  gradient_steps: -1
  train_freq: [1, episode]
  learning_rate: !!float 0.001
  policy_kwargs: {net_arch: [64, 64]}
  env_wrapper:
    - agents.baselines.wrappers.TimeObservation
    - agents.baselines.wrappers.PotentialShaping: {gamma: 0.99}
    - agents.baselines.wrappers.HorizonTermination

brachiation_env/VSABrachiatorMulti-v0:
  n_timesteps: !!float 300000
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true}
  gamma: 0.99
  buffer_size: 200000
  learning_starts: 1000
  noise_type: normal
  noise_std: 0.1
  gradient_steps: -1
  train_freq: [1, episode]
  learning_rate: !!float 0.001
  policy_kwargs: {net_arch: [64, 64]}
  env_wrapper:
    - agents.baselines.wrappers.TimeObservation
    - agents.baselines.wrappers.PotentialShaping: {gamma: 0.99}
    - agents.baselines.wrappers.HorizonTermination
