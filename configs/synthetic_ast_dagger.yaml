# AST in the panoramic space: behaviour cloning, then DAgger (beta from 0.5 to 0).
name: synthetic_ast_dagger
data: synthetic
env: {action_space: panoramic, reward: distance, max_steps: 15}
model: avast
model_config: {tracker: ast}
feature_dim: 128
envs: 64
batch_episodes: 64
lr: 0.001
phases:
  - {algo: bc, updates: 600}
  - {algo: dagger, updates: 3000, beta0: 0.5, beta_min: 0.0}
eval_every: 150
eval_splits: [val_seen, val_unseen]
time_budget_s: 600
