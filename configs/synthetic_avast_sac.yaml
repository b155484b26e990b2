# SAC-discrete with expert demonstrations (RECED, the AVAST paper's section 5) and AVAST (the VRNN tracker, ELBO as
# an auxiliary loss) in the panoramic space, on the quickstart's world: 2,000 updates of noise-injected BC (beta0
# 0.8, as configs/synthetic_avast_dagger.yaml), then SAC-discrete at a tenth of the BC rate with an imitation term
# (il_weight 0.5), its target critics started from the BC policy, the Q heads trained alone for the first 100
# updates, and a small temperature (alpha 0.01 at the start, target entropy 0.2 log |A(s)|). Measured at one
# thread beside another run: val_unseen SR 0.400, the final SAC policy (update 3,504) kept; the selection SR went
# from 0.427 after BC to 0.443-0.458 in the SAC phase; seed 1: 0.446. Without the imitation term SAC lowered it
# (docs/RESULTS.md).
name: synthetic_avast_sac
data: synthetic
synthetic_seed: 0
synthetic: {train_houses: 64, val_seen_paths_per_house: 2}
train_split: train
select_split: val_seen
eval_splits: [val_seen, val_unseen]
env: {action_space: panoramic, tree_k: 5, reward: tree_ndtw, max_steps: 15}
model: avast
model_config: {tracker: avast, feature_dropout: 0.2}
feature_dim: 128
envs: 32
batch_episodes: 32
lr: 0.001
demo_episodes: 512
demo_ratio: 0.25
sac_init_alpha: 0.01
sac_target_entropy: 0.2
phases:
  - {algo: bc, updates: 2000, beta0: 0.8}
  - {algo: sac, updates: 2000, lr: 0.0001, critic_warmup: 100, il_weight: 0.5}  # the 780 s budget ends it
eval_every: 250
eval_limit: 192
checkpoint_every: 500
time_budget_s: 780
seed: 0
