env: lidar-target
env_args:
  n_agents: 3
algo: hmarl-cbf
seed: 0
num_envs: 64
total_env_steps: 1200000
eval_every: 10
eval_episodes: 128
eval_seed: 10000
checkpoint_every: 10
keep_checkpoints: 3
device: cpu
threads: 1
low_level_gradient: score
ppo:
  lr_high: 0.0005
  lr_low: 0.0003
  gamma: 0.99
  gae_lambda: 0.95
  clip: 0.2
  epochs: 4
  minibatches: 4
  entropy_high: 0.01
  entropy_low: 0.0
  value_coef: 0.5
  value_norm: true
  max_grad_norm: 1.0
  anneal_lr: false
offpolicy:
  lr_q: 0.0005
  lr_actor: 0.0003
  lr_critic: 0.0003
  lr_alpha: 0.001
  buffer_high: 20000
  buffer_low: 200000
  batch_high: 256
  batch_low: 512
  updates_high: 64
  updates_low: 128
  warmup: 1000
  tau: 0.01
  eps_start: 1.0
  eps_end: 0.05
  eps_decay_steps: 100000
  n_step_epochs: 4
  mixer_embed: 32
  init_alpha: 0.005
  target_entropy_per_dim: -2.0
  max_grad_norm: 10.0
reward:
  cbf_penalty: 1.0
  skill_switch_cost: 0.0
  revised_lambda: 0.5
  c1: 0.01
  c2: 0.1
  c3: 0.1
  c4: 0.01
  c5: 0.05
  c6: 0.1
  infeasible_penalty: 0.5
network:
  hidden: 64
  init_log_std: -1.0
grouping:
  enabled: false
  group_size: 2
