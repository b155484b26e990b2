# The README's main job (once training meets its targets): a Tree-Transformer on the synthetic world in
# the tree action space, behaviour cloning with the teacher, then DAgger, then REINFORCE with Tree-nDTW.
name: quickstart
data: synthetic
synthetic_seed: 0
train_split: train
select_split: val_seen
eval_splits: [val_seen, val_unseen]
env: {action_space: tree, tree_k: 5, reward: tree_ndtw, max_steps: 15}
model: tree_transformer
model_config: {hidden: 64, heads: 4, language_layers: 1, cross_layers: 2, ffn: 128}
feature_dim: 128
envs: 32
batch_episodes: 32
lr: 0.0005
phases:
  - {algo: bc, updates: 600}
  - {algo: dagger, updates: 400, beta0: 0.5, beta_min: 0.0}
  - {algo: reinforce, updates: 200}
eval_every: 100
time_budget_s: 840
seed: 0
