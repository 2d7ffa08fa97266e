# PPO hyper-parameters (paper Table II, docs/design.md D8), rl-zoo format keyed by env id:
#   python -m rl_zoo3.train --algo ppo --env MBB/Car-v0 --gym-packages mbb_suite --conf-file baselines/ppo.yml
# trains the plain baseline with these values. `mbb-suite train` reads the same file and adds what
# rl-zoo does not know: the MBB variant and V^M artifact (command line), per-tensor gradient clipping
# (as the reference code; `max_grad_norm` below is then applied per tensor) and the task's fixed
# observation scaling, for every arm alike.
# log_std_init = log(init_std / half action range) for rl-zoo; `mbb-suite train` sets the initial
# std per action from the task file's [action] init_std instead (physical units, any action range).
MBB/Car-v1: &car
  n_envs: 1
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  n_steps: 1024
  batch_size: 64
  n_epochs: 10
  learning_rate: !!float 3e-4
  clip_range: 0.2
  gamma: 0.998
  gae_lambda: 1.0
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=nn.Tanh, log_std_init=-1.3862943611198906)"

MBB/Quadrotor-v1:
  <<: *car

MBB/TrapGoal-v1:
  <<: *car

# v0: the initial std was 0.5 in physical units (car 0.5 / 2, quadrotor 0.5 / 3 of the half ranges).
MBB/Car-v0:
  <<: *car

MBB/Quadrotor-v0: &quadrotor_v0
  <<: *car
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=nn.Tanh, log_std_init=-1.791759469228055)"

MBB/TrapGoal-v0:
  <<: *quadrotor_v0
