# AST (the AVAST paper's LSTM tracker) in the panoramic space, behaviour cloning with the teacher.
name: synthetic_ast_bc
data: synthetic
env: {action_space: panoramic, reward: distance, max_steps: 15}
model: avast
model_config: {tracker: ast}
feature_dim: 128
envs: 32
batch_episodes: 64
lr: 0.001
phases:
  - {algo: bc, updates: 3000}
eval_every: 150
eval_splits: [val_seen, val_unseen]
time_budget_s: 300
