# AST with the external memory (one slot per decision, read through the memory's LSTM) in the panoramic space:
# behaviour cloning with the teacher. The same policy without memory: configs/synthetic_ast_bc.yaml with the
# same updates; python -m benchmarks.memory_dagger_ablation measures both side by side.
name: synthetic_ast_memory
data: synthetic
env: {action_space: panoramic, reward: distance, max_steps: 15}
model: avast
model_config: {tracker: ast, memory: true, memory_dim: 128, memory_slots: 32}
feature_dim: 128
envs: 32
batch_episodes: 64
lr: 0.001
phases:
  - {algo: bc, updates: 600}
eval_every: 150
eval_splits: [val_seen, val_unseen]
time_budget_s: 0  # stopped by its update count
