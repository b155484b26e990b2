# SAC-discrete with expert demonstrations (RECED / R2D3) and the Tree-Transformer in the tree action space, on the
# quickstart's world and model: 1,200 updates of noise-injected BC (beta0 0.6, as the quickstart), then SAC-discrete
# at a tenth of the BC rate with an imitation term (il_weight 0.5: the cross-entropy to the oracle's labels along
# the sampled paths, the IL + RL mixture). The SAC phase starts its target critics from the BC policy, trains the
# Q heads alone for its first 100 updates (critic_warmup) and keeps the temperature small (alpha 0.01 at the start,
# target entropy 0.2 log |A(s)|). Measured at one thread beside another run: val_unseen SR 0.454, the policy
# of SAC update 1,485 kept (selection SR 0.411 after BC, 0.474 at 1,400); seed 1: 0.527. Without the imitation term, SAC lowered
# the BC policy's SR in every variant tried (docs/RESULTS.md).
name: synthetic_tree_sac
data: synthetic
synthetic_seed: 0
synthetic: {train_houses: 64, val_seen_paths_per_house: 2}
train_split: train
select_split: val_seen
eval_splits: [val_seen, val_unseen]
env: {action_space: tree, tree_k: 5, reward: tree_ndtw, max_steps: 15}
model: tree_transformer
model_config: {hidden: 64, heads: 4, language_layers: 1, cross_layers: 2, ffn: 128, feature_dropout: 0.2,
               object_words: true}
feature_dim: 128
envs: 32
batch_episodes: 32
lr: 0.001
demo_episodes: 512
demo_ratio: 0.25
sac_init_alpha: 0.01
sac_target_entropy: 0.2
phases:
  - {algo: bc, updates: 1200, beta0: 0.6}
  - {algo: sac, updates: 1000, lr: 0.0001, critic_warmup: 100, il_weight: 0.5}  # the 780 s budget ends it
eval_every: 200
eval_limit: 192
checkpoint_every: 500
time_budget_s: 780
seed: 0
