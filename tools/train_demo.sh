#!/usr/bin/env bash
# Reproduces the bundled demo checkpoint v5 (intercmdm_core/checkpoints/demo) from the CMU data in
# ../shared/data/cmu (pairs, salsa, single, single_more, single_mp). See the model card.
#
# v5 continues demo v4 (the checkpoint of commit 8c8eef6, made by that commit's tools/train_demo.sh
# from v3, and so on back to v1), taken from the git history, so a clone with history reproduces it.
# Only the VAE is trained; the DiT stays v4's (it works on the new latents as measured: model card).
# 1. the whole VAE, 600 steps, with the metric joint-position term (train.vae_joint_weight, cm²: the
#    normalised reconstruction weighs a centimetre of height some 60 times one along the walking
#    direction, so the decoded trajectories were loose), v4's other terms, rigid bones;
# 2. the whole VAE again, 1200 steps from 1, with a stronger anti-jitter term (acceleration 0.03);
# 3. the decoder alone, 600 steps from 2, with latent noise 0.3 as v3/v4's decoder (robust to the
#    DiT's latents); the encoder, and so every latent and the latent scale, stay those of 2.
# The checkpoint is v4's with this VAE and its latent scale.
# Threads: OMP_NUM_THREADS=1 while other work shares the 2 cores; 2 on an idle machine.
set -euo pipefail
cd "$(dirname "$0")/.."
CMU=${CMU:-../shared/data/cmu}
PY=${PY:-.venv/bin/python}
RUNS=${RUNS:-runs}
V4_COMMIT=${V4_COMMIT:-8c8eef6}
JOINT=${JOINT:-0.002}
DEC_ACC=${DEC_ACC:-0.03}
# kept out of training, used for the reconstruction numbers of the model card
HOLDOUT="20_05+21_05,007_10,005_16,006_09,002_03,60_12+61_12,94_14,135_05,test_jumping_1"
mkdir -p "$RUNS/v4"
if [ ! -f "$RUNS/v4/model.safetensors" ]; then
    git archive "$V4_COMMIT" intercmdm_core/checkpoints/demo | tar -x -C "$RUNS/v4" --strip-components=3
fi
# v4's VAE terms (tools/train_demo.sh of 8c8eef6) plus the joint term
COMMON=(--data cmu:$CMU --preset demo --ckpt-every 100 --log-every 10 --device auto --holdout "$HOLDOUT"
        --set vae.rigid_latents=1 --set train.vae_batch_size=64 --set train.vae_lr=0.0001
        --set train.vae_pos_weight=16.0 --set train.vae_vel_weight=4.0 --set train.vae_bone_aug=0.1
        --set "train.lr_milestones=[0.8,0.95]" --set train.vae_bone_weight=0.005
        --set train.vae_joint_weight=$JOINT)
# (a finished stage is not run again: delete its folder under $RUNS to redo it)
if [ ! -f "$RUNS/v5_vae1/final/model.safetensors" ]; then
    $PY -m intercmdm_core train-vae "${COMMON[@]}" --out $RUNS/v5_vae1 --init $RUNS/v4 --steps 600 \
        --set train.vae_acc_weight=0.01
fi
if [ ! -f "$RUNS/v5_vae2/final/model.safetensors" ]; then
    $PY -m intercmdm_core train-vae "${COMMON[@]}" --out $RUNS/v5_vae2 --init $RUNS/v5_vae1/final --steps 1200 \
        --set train.vae_acc_weight=0.03
fi
if [ ! -f "$RUNS/v5_dec/final/model.safetensors" ]; then
    $PY -m intercmdm_core train-vae "${COMMON[@]}" --out $RUNS/v5_dec --init $RUNS/v5_vae2/final --steps 600 \
        --set train.vae_acc_weight=$DEC_ACC --set train.vae_decoder_only=true --set train.vae_latent_noise=0.3
fi
rm -rf intercmdm_core/checkpoints/demo.new
$PY - "$RUNS/v4" "$RUNS/v5_dec/final" intercmdm_core/checkpoints/demo.new <<'PYEOF'
import json, sys
from intercmdm_core.checkpoint import replace_weights
base, donor, dst = sys.argv[1:]
scale = json.load(open(f"{donor}/config.json"))["extra"]["latent_scale"]
replace_weights(base, donor, "vae", dst, {"latent_scale": scale})
PYEOF
[ -f intercmdm_core/checkpoints/demo/MODEL_CARD.md ] && cp intercmdm_core/checkpoints/demo/MODEL_CARD.md intercmdm_core/checkpoints/demo.new/
rm -rf intercmdm_core/checkpoints/demo && mv intercmdm_core/checkpoints/demo.new intercmdm_core/checkpoints/demo
echo "demo checkpoint written to intercmdm_core/checkpoints/demo"
