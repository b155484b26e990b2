# A one-minute end-to-end run for tests: behaviour cloning, a little DAgger and REINFORCE, tiny model.
name: smoke
data: synthetic
synthetic_seed: 0
train_split: train
select_split: val_seen
eval_splits: [val_seen]
env: {action_space: tree, tree_k: 5, reward: tree_ndtw, max_steps: 15}
model: tree_transformer
model_config: {hidden: 32, heads: 2, language_layers: 1, cross_layers: 1, ffn: 64}
feature_dim: 64
envs: 8
batch_episodes: 8
lr: 0.001
phases:
  - {algo: bc, updates: 6}
  - {algo: dagger, updates: 3}
  - {algo: reinforce, updates: 3}
eval_every: 6
time_budget_s: 0  # stopped by its update count, on any machine
seed: 0
