# AST reading a contrastively pre-trained joint representation: 300 updates of alignment pre-training
# (aligned / misaligned viewpoint-instruction pairs), then behaviour cloning; python -m
# benchmarks.alignment_tables --checkpoint RUN/phases/01-contrastive prints the pairs' accuracy.
name: synthetic_ast_contrastive
data: synthetic
env: {action_space: panoramic, reward: distance, max_steps: 15}
model: avast
model_config: {tracker: ast, alignment: true, alignment_dim: 64}
feature_dim: 128
envs: 32
batch_episodes: 64
lr: 0.001
phases:
  - {algo: contrastive, updates: 300}
  - {algo: bc, updates: 600}
eval_every: 150
eval_splits: [val_seen, val_unseen]
time_budget_s: 0  # stopped by its update count
