# Tree-Transformer, tree space: behaviour cloning, then SAC-discrete with expert demonstrations (RECED).
name: synthetic_sac_tree
data: synthetic
env: {action_space: tree, tree_k: 5, reward: tree_ndtw, max_steps: 15}
model: tree_transformer
model_config: {hidden: 64, heads: 4, language_layers: 1, cross_layers: 2, ffn: 128}
feature_dim: 128
envs: 32
batch_episodes: 32
lr: 0.0005
demo_episodes: 512
demo_ratio: 0.25
phases:
  - {algo: bc, updates: 400}
  - {algo: sac, updates: 600}
eval_every: 100
eval_splits: [val_seen, val_unseen]
time_budget_s: 840
