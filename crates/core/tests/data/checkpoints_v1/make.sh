#!/usr/bin/env bash
# How the checkpoints in this folder were made: by the `diffpolicy` binary of commit 4809b21 (before
# the crate split and the policy trait of issue #20), two training steps of each policy kind on the
# obstacle task with tiny networks, then `diffpolicy predict` on a fixed observation window with
# seed 0. tests/checkpoints_v1.rs loads them with the current code and must get the same actions:
# a checkpoint written by an older diffpolicy keeps loading and predicting the same.
#
#   BIN=path/to/diffpolicy crates/core/tests/data/checkpoints_v1/make.sh
set -euo pipefail
cd "$(dirname "$0")"
BIN=${BIN:?set BIN to the diffpolicy binary}
PY=${PY:-python3}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
common=(--preset obstacle-tiny --set train.steps=2 --set train.checkpoint_every=2 --set train.log_every=1
  --set task.n_demos=4 --set train.batch_size=4 --set train.threads=1 --set train.val_ratio=0.0)
unet=(--set 'policy.unet.down_dims=[8, 16]' --set policy.unet.diffusion_step_embed_dim=8 --set policy.unet.n_groups=4)
train() { # name, extra args...
  local name=$1; shift
  "$BIN" train "${common[@]}" "$@" --out "$work/$name" >/dev/null 2>&1 || { echo "training $name failed"; exit 1; }
  cp "$work/$name/checkpoints/latest.safetensors" "$name.safetensors"
}
train diffusion "${unet[@]}"
train diffusion_ddim "${unet[@]}" --set 'policy.scheduler.sampler="ddim"' --set eval.num_inference_steps=4
train transformer --set 'policy.network="transformer"' --set 'policy.transformer={n_layer = 1, n_head = 2, n_emb = 8, p_drop_emb = 0.0, p_drop_attn = 0.0, causal_attn = true, time_as_cond = true, obs_as_cond = true, n_cond_layers = 0}'
train bc_mse "${unet[@]}" --set 'policy.kind="bc_mse"'
train lstm_gmm --set 'policy.kind="lstm_gmm"' --set policy.horizon=4 --set policy.n_obs_steps=1 --set policy.n_action_steps=1 \
  --set 'policy.lstm_gmm={rnn_hidden_dim = 8, rnn_num_layers = 1, num_modes = 2}'
train ibc --set 'policy.kind="ibc"' --set policy.horizon=2 --set policy.n_action_steps=1 \
  --set 'policy.ibc={hidden_dim = 8, num_hidden_layers = 1, train_n_neg = 4, pred_n_iter = 2, pred_n_samples = 8}'
train edm "${unet[@]}" --set 'policy.kind="edm"'
train consistency "${unet[@]}" --set 'policy.kind="consistency"' \
  --set "policy.consistency={teacher_checkpoint = \"$PWD/edm.safetensors\"}"
# One observation window (B = 2, T_o = 2, obs_dim = 2), and the actions each checkpoint predicts from it.
"$PY" - <<'PY'
import torch
from safetensors.torch import save_file
obs = torch.tensor([0.0, -0.5, 0.01, -0.49, 0.1, -0.3, 0.12, -0.28]).reshape(2, 2, 2)
save_file({"obs": obs}, "input.safetensors")
PY
for name in diffusion diffusion_ddim transformer bc_mse ibc edm consistency; do
  "$BIN" predict --checkpoint "$name.safetensors" --input input.safetensors --output "$name.actions.safetensors" --seed 0 >/dev/null
done
ls -la
