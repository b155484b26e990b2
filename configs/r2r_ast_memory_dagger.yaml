# Real R2R: the seq2seq floor (configs/r2r_seq2seq_bc.yaml: AST, teacher forcing then student forcing with the
# DAgger oracle's get-back labels) with the external memory; the paper's repeated-error rate and sub-dataset
# path lengths: vlndist eval --checkpoint RUN --split dev_unseen --sub-splits. Sized as the floor's config.
name: r2r_ast_memory_dagger
data: r2r
train_split: train_rest
select_split: val_seen_rest
eval_splits: [val_seen_rest, dev_unseen]
env: {action_space: panoramic, reward: distance, max_steps: 15}
model: avast
model_config: {tracker: ast, hidden: 128, feature_dropout: 0.2, memory: true}
feature_dim: 256
envs: 32
batch_episodes: 64
lr: 0.001
phases:
  - {algo: bc, updates: 1500}
  - {algo: dagger, updates: 1500, beta0: 0.5, beta_min: 0.0}
eval_every: 500
eval_limit: 300
checkpoint_every: 500
time_budget_s: 0  # stopped by its update counts
seed: 0
