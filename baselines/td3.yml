# TD3 hyper-parameters (paper Table II, docs/design.md D8), rl-zoo format keyed by env id. MBB-TD3 is
# selected by `mbb-suite train --algo td3 --variant vi-fixed` (the V^M target lives outside this file).
MBB/Car-v1: &car
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  gamma: 0.99
  buffer_size: 1000000
  batch_size: 256
  tau: 0.005
  policy_delay: 2
  target_policy_noise: 0.2
  target_noise_clip: 0.5
  learning_starts: 25000
  train_freq: 1
  gradient_steps: 1
  noise_type: 'normal'
  noise_std: 0.1
  policy_kwargs: "dict(net_arch=[256, 256])"

MBB/Quadrotor-v1:
  <<: *car

MBB/TrapGoal-v1:
  <<: *car

MBB/Car-v0:
  <<: *car

MBB/Quadrotor-v0:
  <<: *car

MBB/TrapGoal-v0:
  <<: *car
