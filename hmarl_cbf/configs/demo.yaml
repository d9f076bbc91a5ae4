# The main job (`make demo` / `hmarl demo`): HMARL-CBF on lidar-target, 3 agents, 3 obstacles,
# sized to finish in about 10 minutes on 2 CPU cores.
env: lidar-target
env_args: {n_agents: 3}
algo: hmarl-cbf
seed: 0
num_envs: 64
total_env_steps: 1200000
eval_every: 10
eval_episodes: 128
checkpoint_every: 10
# goal bonus of the low-level reward (RewardConfig.c6): on lidar-target 0.94 vs 0.89 without
reward: {c6: 0.1}
