#!/usr/bin/env bash
# Reproduces the bundled demo checkpoint v3 (intercmdm_core/checkpoints/demo) from the CMU data in
# ../shared/data/cmu (pairs, salsa, single, single_more, single_mp). See the model card.
#
# v3 fine-tunes demo v2 (the checkpoint of commit 7a6e015, made by that commit's tools/train_demo.sh
# from v1), taken from the git history, so a clone with history reproduces it. Stages:
# 1. the VAE's decoder alone (the encoder, and so every latent, stays v2's), with the bone-length and
#    acceleration terms and latent noise (docs/DESIGN.md, "VAE"): less stretch and jitter at the source;
# 2. the DiT, from v2's weights, on the same latents, with a decaying learning rate (v2 stopped at
#    step 1500 of 2000, before its decay).
# Threads: OMP_NUM_THREADS=1 while other work shares the 2 cores; 2 on an idle machine.
set -euo pipefail
cd "$(dirname "$0")/.."
CMU=${CMU:-../shared/data/cmu}
PY=${PY:-.venv/bin/python}
RUNS=${RUNS:-runs}
V2_COMMIT=${V2_COMMIT:-7a6e015}
VAE_STEPS=${VAE_STEPS:-600}
DIT_STEPS=${DIT_STEPS:-1500}
# kept out of training, used for the reconstruction numbers of the model card
HOLDOUT="20_05+21_05,007_10,005_16,006_09,002_03,60_12+61_12,94_14,135_05,test_jumping_1"
mkdir -p "$RUNS/v2"
if [ ! -f "$RUNS/v2/model.safetensors" ]; then
    git archive "$V2_COMMIT" intercmdm_core/checkpoints/demo | tar -x -C "$RUNS/v2" --strip-components=3
fi
$PY -m intercmdm_core train-vae --data cmu:$CMU --out $RUNS/v3_vae --init $RUNS/v2 --preset demo \
    --steps $VAE_STEPS --ckpt-every 200 --log-every 10 --device auto --holdout "$HOLDOUT" \
    --set train.vae_batch_size=64 --set train.vae_lr=0.0001 --set train.vae_pos_weight=16.0 \
    --set train.vae_vel_weight=4.0 --set train.vae_bone_aug=0.1 --set "train.lr_milestones=[0.8,0.95]" \
    --set train.vae_decoder_only=true --set train.vae_bone_weight=0.005 --set train.vae_acc_weight=0.01 \
    --set train.vae_latent_noise=0.3
$PY -m intercmdm_core train-dit --data cmu:$CMU --vae $RUNS/v3_vae/final --init $RUNS/v2 --out $RUNS/v3_dit \
    --preset demo --steps $DIT_STEPS --ckpt-every 100 --log-every 10 --device auto --holdout "$HOLDOUT" \
    --independent-pairs 96 --independent-fraction 0.2 --mirror --yaws 4 \
    --set train.batch_size=16 --set train.seq_frames=144 --set train.lr=0.0001 \
    --set "train.lr_milestones=[0.5,0.8]"
rm -rf intercmdm_core/checkpoints/demo.new
mkdir -p intercmdm_core/checkpoints/demo.new
# the checkpoint carries the clean-up pass's settings of today's code, not those of the training run
$PY - "$RUNS/v3_dit/final" intercmdm_core/checkpoints/demo.new <<'PYEOF'
import dataclasses, json, sys
from safetensors.torch import load_file
from intercmdm_core.checkpoint import save_checkpoint
from intercmdm_core.config import CleanupConfig, InterCMDMConfig
src, dst = sys.argv[1], sys.argv[2]
d = json.load(open(f"{src}/config.json"))
d["config"]["cleanup"] = dataclasses.asdict(CleanupConfig())
save_checkpoint(dst, InterCMDMConfig.from_dict(d["config"]), load_file(f"{src}/model.safetensors"), d["extra"])
PYEOF
[ -f intercmdm_core/checkpoints/demo/MODEL_CARD.md ] && cp intercmdm_core/checkpoints/demo/MODEL_CARD.md intercmdm_core/checkpoints/demo.new/
rm -rf intercmdm_core/checkpoints/demo && mv intercmdm_core/checkpoints/demo.new intercmdm_core/checkpoints/demo
echo "demo checkpoint written to intercmdm_core/checkpoints/demo"
