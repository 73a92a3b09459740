#!/usr/bin/env bash
# Reproduces the bundled demo checkpoint v5 (intercmdm_core/checkpoints/demo) from the CMU data in
# ../shared/data/cmu (pairs, salsa, single, single_more, single_mp). See the model card.
#
# v5 fine-tunes demo v4 (the checkpoint of commit 8c8eef6, made by that commit's tools/train_demo.sh
# from v3, and so on back to v1), taken from the git history, so a clone with history reproduces it.
# 1. the whole VAE (encoder too, so the latents change) with the metric joint term
#    (train.vae_joint_weight: the squared joint error in cm², every axis alike; docs/DESIGN.md "VAE"),
#    in three stages of 600, 1200 and 3000 steps (each with its own decaying lr: the runs that chose
#    them were made one after another, and this is how they were measured);
# 2. the decoder alone on those latents, with latent noise, a stronger acceleration term and the floor
#    term (train.vae_floor_weight);
# 3. v4's DiT continued on the new latents, with the torso-intrusion term, as v4's was.
# About 80 minutes on 2 cores (AMD EPYC Zen 3, AVX2): 5400 VAE steps at 1.3-1.4 steps/s, the DiT
# 600 steps at 1-2 steps/s.
# Threads: OMP_NUM_THREADS=1 while other work shares the 2 cores; 2 on an idle machine.
set -euo pipefail
cd "$(dirname "$0")/.."
CMU=${CMU:-../shared/data/cmu}
PY=${PY:-.venv/bin/python}
RUNS=${RUNS:-runs}
V4_COMMIT=${V4_COMMIT:-8c8eef6}
DIT_STEPS=${DIT_STEPS:-600}
DIT_LR=${DIT_LR:-0.00005}
INTRUSION=${INTRUSION:-0.005}
INTRUSION_MAX_LEVEL=${INTRUSION_MAX_LEVEL:-0.3}
# kept out of training, used for the reconstruction numbers of the model card
HOLDOUT="20_05+21_05,007_10,005_16,006_09,002_03,60_12+61_12,94_14,135_05,test_jumping_1"
mkdir -p "$RUNS/v4"
if [ ! -f "$RUNS/v4/model.safetensors" ]; then
    git archive "$V4_COMMIT" intercmdm_core/checkpoints/demo | tar -x -C "$RUNS/v4" --strip-components=3
fi
# v4's VAE flags: position weight 16, anti-jitter 4, body-proportion copies ±10 %, bone 0.005, rigid bones
VAE_FLAGS=(--data "cmu:$CMU" --preset demo --ckpt-every 250 --log-every 10 --device auto --holdout "$HOLDOUT"
    --set vae.rigid_latents=1 --set train.vae_batch_size=64 --set train.vae_lr=0.0001
    --set train.vae_pos_weight=16.0 --set train.vae_vel_weight=4.0 --set train.vae_bone_aug=0.1
    --set "train.lr_milestones=[0.8,0.95]" --set train.vae_bone_weight=0.005)
# (a finished stage is not run again: delete its folder under $RUNS to redo it)
stage() {   # name, init, steps, extra flags...
    local name=$1 init=$2 steps=$3
    shift 3
    if [ ! -f "$RUNS/$name/final/model.safetensors" ]; then
        $PY -m intercmdm_core train-vae --out "$RUNS/$name" --init "$init" --steps "$steps" "${VAE_FLAGS[@]}" "$@"
    fi
}
stage v5_vae1 "$RUNS/v4" 600 --set train.vae_joint_weight=0.002 --set train.vae_acc_weight=0.01
stage v5_vae2 "$RUNS/v5_vae1/final" 1200 --set train.vae_joint_weight=0.006 --set train.vae_acc_weight=0.03
stage v5_vae3 "$RUNS/v5_vae2/final" 3000 --set train.vae_joint_weight=0.006 --set train.vae_acc_weight=0.03
stage v5_dec "$RUNS/v5_vae3/final" 600 --set train.vae_decoder_only=true --set train.vae_latent_noise=0.3 \
    --set train.vae_joint_weight=0.006 --set train.vae_acc_weight=0.3 --set train.vae_floor_weight=1.0
# v4 with the new VAE and that VAE's latent scale (the encoder changed), and today's clean-up settings
$PY - "$RUNS/v4" "$RUNS/v5_dec/final" "$RUNS/v5_base" <<'PYEOF'
import dataclasses, json, sys, tempfile
from safetensors.torch import load_file
from intercmdm_core.checkpoint import replace_weights, save_checkpoint
from intercmdm_core.config import CleanupConfig, InterCMDMConfig
base, donor, dst = sys.argv[1], sys.argv[2], sys.argv[3]
d = json.load(open(f"{base}/config.json"))
d["config"]["cleanup"] = dataclasses.asdict(CleanupConfig())
scale = json.load(open(f"{donor}/config.json"))["extra"]["latent_scale"]
with tempfile.TemporaryDirectory() as tmp:
    save_checkpoint(tmp, InterCMDMConfig.from_dict(d["config"]), load_file(f"{base}/model.safetensors"), d["extra"])
    replace_weights(tmp, donor, "vae", dst, {"latent_scale": scale})
PYEOF
if [ "$DIT_STEPS" -gt 0 ]; then
    if [ ! -f "$RUNS/v5_dit/final/model.safetensors" ]; then
    $PY -m intercmdm_core train-dit --data "cmu:$CMU" --vae "$RUNS/v5_dec/final" --init "$RUNS/v5_base" --out "$RUNS/v5_dit" \
        --preset demo --steps "$DIT_STEPS" --ckpt-every 100 --log-every 10 --device auto --holdout "$HOLDOUT" \
        --independent-pairs 96 --independent-fraction 0.2 --mirror --yaws 4 \
        --set vae.rigid_latents=1 --set train.intrusion_weight=$INTRUSION --set train.intrusion_max_level=$INTRUSION_MAX_LEVEL \
        --set train.distance_weight=0 --set train.batch_size=16 --set train.seq_frames=144 --set train.lr=$DIT_LR \
        --set "train.lr_milestones=[0.5,0.8]"
    fi
    FINAL=$RUNS/v5_dit/final
else
    FINAL=$RUNS/v5_base
fi
rm -rf intercmdm_core/checkpoints/demo.new
mkdir -p intercmdm_core/checkpoints/demo.new
cp "$FINAL/config.json" "$FINAL/model.safetensors" intercmdm_core/checkpoints/demo.new/
[ -f intercmdm_core/checkpoints/demo/MODEL_CARD.md ] && cp intercmdm_core/checkpoints/demo/MODEL_CARD.md intercmdm_core/checkpoints/demo.new/
rm -rf intercmdm_core/checkpoints/demo && mv intercmdm_core/checkpoints/demo.new intercmdm_core/checkpoints/demo
echo "demo checkpoint written to intercmdm_core/checkpoints/demo"
