# Real R2R: the floor to beat, a plain sequence-to-sequence follower in the panoramic action space: the AST
# navigator of the AVAST paper (section 4 without the variational tracker: an instruction LSTM, and an LSTM
# decoder that attends over the instruction and the 36 views each step), trained with the teacher, then with
# student forcing (the policy acts, the oracle labels every step: DAgger with beta = 0). Splits as
# configs/r2r_tree_reinforce.yaml. Sized for 60 minutes on 2 CPU cores.
name: r2r_seq2seq_bc
data: r2r
train_split: train_rest
select_split: val_seen_rest
eval_splits: [val_seen_rest, dev_unseen]
env: {action_space: panoramic, reward: distance, max_steps: 15}
model: avast
model_config: {tracker: ast, hidden: 128, feature_dropout: 0.2}
feature_dim: 256
envs: 32
batch_episodes: 64
lr: 0.001
phases:
  - {algo: bc, updates: 1500}
  - {algo: dagger, updates: 1500, beta0: 0.0, beta_min: 0.0}
eval_every: 500
eval_limit: 300
checkpoint_every: 500
time_budget_s: 3300
seed: 0
