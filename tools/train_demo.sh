#!/usr/bin/env bash
# Reproduces the bundled demo checkpoint (intercmdm_core/checkpoints/demo) from the CMU data in
# ../shared/data/cmu. About 11 + 16 + 45 min (VAE, three stages) + 15 min (DiT) on a 2-core CPU. See the model card.
set -euo pipefail
cd "$(dirname "$0")/.."
CMU=${CMU:-../shared/data/cmu}
PY=${PY:-.venv/bin/python}
HOLDOUT="20_05+21_05,007_10,005_16,006_09,002_03"   # kept out of training, used for the recon numbers
VAE_SET=(--set train.vae_batch_size=64 --set train.vae_lr=0.0005 --set train.vae_pos_weight=16.0)
$PY -m intercmdm_core train-vae --data cmu:$CMU --out runs/demo_vae --preset demo --steps 1500 \
    --ckpt-every 250 --log-every 25 --device auto --holdout "$HOLDOUT" "${VAE_SET[@]}"
# stage 2: continue from stage 1 with the lr kept high for longer
$PY -m intercmdm_core train-vae --data cmu:$CMU --out runs/demo_vae2 --init runs/demo_vae/final --preset demo \
    --steps 4000 --ckpt-every 250 --log-every 25 --device auto --holdout "$HOLDOUT" "${VAE_SET[@]}" \
    --set "train.lr_milestones=[0.85,0.95]"
# stage 3: a warm restart from stage 2 at a lower lr
$PY -m intercmdm_core train-vae --data cmu:$CMU --out runs/demo_vae3 --init runs/demo_vae2/final --preset demo \
    --steps 5000 --ckpt-every 250 --log-every 25 --device auto --holdout "$HOLDOUT" "${VAE_SET[@]}" \
    --set train.vae_lr=0.0003 --set "train.lr_milestones=[0.8,0.95]"
$PY -m intercmdm_core train-dit --data cmu:$CMU --vae runs/demo_vae3/final --out runs/demo_dit --preset demo \
    --steps 3000 --ckpt-every 250 --log-every 25 --device auto --holdout "$HOLDOUT" \
    --independent-pairs 64 --independent-fraction 0.25 --mirror --yaws 4 \
    --set train.batch_size=16 --set train.seq_frames=144 --set train.lr=0.0003
rm -rf intercmdm_core/checkpoints/demo.new
mkdir -p intercmdm_core/checkpoints
cp -r runs/demo_dit/final intercmdm_core/checkpoints/demo.new
[ -f intercmdm_core/checkpoints/demo/MODEL_CARD.md ] && cp intercmdm_core/checkpoints/demo/MODEL_CARD.md intercmdm_core/checkpoints/demo.new/
rm -rf intercmdm_core/checkpoints/demo && mv intercmdm_core/checkpoints/demo.new intercmdm_core/checkpoints/demo
echo "demo checkpoint written to intercmdm_core/checkpoints/demo"
