#!/usr/bin/env bash
# Reproduces the bundled demo checkpoint v4 (intercmdm_core/checkpoints/demo) from the CMU data in
# ../shared/data/cmu (pairs, salsa, single, single_more, single_mp). See the model card.
#
# v4 fine-tunes demo v3 (the checkpoint of commit 60af26b, made by that commit's tools/train_demo.sh
# from v2, and so on back to v1), taken from the git history, so a clone with history reproduces it.
# One stage: the VAE's decoder alone (the encoder, and so every latent, stays v3's = v2's, and the DiT
# stays v3's), now with rigid bones (vae.rigid_latents = 1: every joint is placed along its decoded
# direction at the bone lengths decoded for the take's first 4 frames; docs/DESIGN.md, "VAE"), and
# trained through that stage with v3's bone-length and acceleration terms and latent noise.
# Threads: OMP_NUM_THREADS=1 while other work shares the 2 cores; 2 on an idle machine.
set -euo pipefail
cd "$(dirname "$0")/.."
CMU=${CMU:-../shared/data/cmu}
PY=${PY:-.venv/bin/python}
RUNS=${RUNS:-runs}
V3_COMMIT=${V3_COMMIT:-60af26b}
VAE_STEPS=${VAE_STEPS:-600}
RIGID=${RIGID:-1}
# kept out of training, used for the reconstruction numbers of the model card
HOLDOUT="20_05+21_05,007_10,005_16,006_09,002_03,60_12+61_12,94_14,135_05,test_jumping_1"
mkdir -p "$RUNS/v3"
if [ ! -f "$RUNS/v3/model.safetensors" ]; then
    git archive "$V3_COMMIT" intercmdm_core/checkpoints/demo | tar -x -C "$RUNS/v3" --strip-components=3
fi
$PY -m intercmdm_core train-vae --data cmu:$CMU --out $RUNS/v4_vae --init $RUNS/v3 --preset demo \
    --steps $VAE_STEPS --ckpt-every 100 --log-every 10 --device auto --holdout "$HOLDOUT" \
    --set vae.rigid_latents=$RIGID \
    --set train.vae_batch_size=64 --set train.vae_lr=0.0001 --set train.vae_pos_weight=16.0 \
    --set train.vae_vel_weight=4.0 --set train.vae_bone_aug=0.1 --set "train.lr_milestones=[0.8,0.95]" \
    --set train.vae_decoder_only=true --set train.vae_bone_weight=0.005 --set train.vae_acc_weight=0.01 \
    --set train.vae_latent_noise=0.3
rm -rf intercmdm_core/checkpoints/demo.new
# v3 with its VAE section set to rigid bones and its VAE weights replaced by the fine-tuned ones; the
# checkpoint carries the clean-up pass's settings of today's code, not those of the training runs
$PY - "$RUNS/v3" "$RUNS/v4_vae/final" intercmdm_core/checkpoints/demo.new "$RIGID" <<'PYEOF'
import dataclasses, json, sys, tempfile
from safetensors.torch import load_file
from intercmdm_core.checkpoint import replace_weights, save_checkpoint
from intercmdm_core.config import CleanupConfig, InterCMDMConfig
base, donor, dst, rigid = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
d = json.load(open(f"{base}/config.json"))
d["config"]["cleanup"] = dataclasses.asdict(CleanupConfig())
d["config"]["vae"]["rigid_latents"] = rigid
with tempfile.TemporaryDirectory() as tmp:
    save_checkpoint(tmp, InterCMDMConfig.from_dict(d["config"]), load_file(f"{base}/model.safetensors"), d["extra"])
    replace_weights(tmp, donor, "vae", dst)
PYEOF
[ -f intercmdm_core/checkpoints/demo/MODEL_CARD.md ] && cp intercmdm_core/checkpoints/demo/MODEL_CARD.md intercmdm_core/checkpoints/demo.new/
rm -rf intercmdm_core/checkpoints/demo && mv intercmdm_core/checkpoints/demo.new intercmdm_core/checkpoints/demo
echo "demo checkpoint written to intercmdm_core/checkpoints/demo"
