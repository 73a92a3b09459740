#!/usr/bin/env bash
# Reproduces the bundled demo checkpoint v9 (intercmdm_core/checkpoints/demo) from the CMU data in
# ../shared/data/cmu (pairs, salsa, single, single_more, single_mp). See the model card.
#
# v9 is v8 with its VAE's decoder trained alone 6000 steps more at lr 1e-3 (stage 8; V9D=0 ships v8).
# v8 is v7 with its DiT weights the mean of v7's and of a run 1800 steps on from them with the CMU pairs
# weighted 6 and the synchronized walk 20_05+21_05 in the DiT's data (stage 6; V8=0 ships v7).
# v7 is v6 with its DiT trained 3600 steps more with the CMU pairs weighted 3 (stage 5; V7=0 ships v6).
# v6 is v5 with a new VAE and its DiT continued on the new latents (stage 4 below; V6=0 ships v5).
# v5 is v4 with its DiT trained 600 steps more on data whose symmetric pairs carry a caption per person
# (train.symmetric_own_captions; stage 3 below). v4 fine-tunes demo v3 (the checkpoint of commit 60af26b, made by that commit's tools/train_demo.sh
# from v2, and so on back to v1), taken from the git history, so a clone with history reproduces it.
# 1. the VAE's decoder alone (the encoder, and so every latent, stays v3's = v2's), now with rigid bones
#    (vae.rigid_latents = 1: every joint is placed along its decoded direction at the bone lengths
#    decoded for the take's first 4 frames; docs/DESIGN.md, "VAE"), trained through that stage with
#    v3's bone-length and acceleration terms and latent noise;
# Threads: OMP_NUM_THREADS=1 while other work shares the 2 cores; 2 on an idle machine.
set -euo pipefail
cd "$(dirname "$0")/.."
CMU=${CMU:-../shared/data/cmu}
PY=${PY:-.venv/bin/python}
RUNS=${RUNS:-runs}
V3_COMMIT=${V3_COMMIT:-60af26b}
VAE_STEPS=${VAE_STEPS:-600}
RIGID=${RIGID:-1}
DIT_STEPS=${DIT_STEPS:-600}
DIT_LR=${DIT_LR:-0.00005}
V5_STEPS=${V5_STEPS:-600}
INTRUSION=${INTRUSION:-0.005}
INTRUSION_MAX_LEVEL=${INTRUSION_MAX_LEVEL:-0.3}
DISTANCE=${DISTANCE:-0}
# kept out of training, used for the reconstruction numbers of the model card
HOLDOUT="20_05+21_05,007_10,005_16,006_09,002_03,60_12+61_12,94_14,135_05,test_jumping_1"
# kept out of the DiT's data in stage 6 (v8): the same without the synchronized walk 20_05+21_05, which
# stays out of every VAE stage (model card, "v8")
DIT_HOLDOUT="007_10,005_16,006_09,002_03,60_12+61_12,94_14,135_05,test_jumping_1"
# the flags every VAE stage shares, and those every DiT stage shares
VAE_FLAGS=(--set vae.rigid_latents=$RIGID --set train.vae_batch_size=64 --set train.vae_lr=0.0001
    --set train.vae_pos_weight=16.0 --set train.vae_vel_weight=4.0 --set train.vae_bone_aug=0.1
    --set "train.lr_milestones=[0.8,0.95]" --set train.vae_bone_weight=0.005)
DIT_FLAGS=(--preset demo --ckpt-every 100 --log-every 10 --device auto --holdout "$HOLDOUT"
    --independent-pairs 96 --independent-fraction 0.2 --mirror --yaws 4
    --set vae.rigid_latents=$RIGID --set train.intrusion_weight=$INTRUSION
    --set train.intrusion_max_level=$INTRUSION_MAX_LEVEL --set train.distance_weight=$DISTANCE
    --set train.batch_size=16 --set train.seq_frames=144 --set train.lr=$DIT_LR
    --set "train.lr_milestones=[0.5,0.8]")
# the helpers every stage below shares (the arrays and variables they read are set before their first call)
# a checkpoint with the DiT of the first and the VAE of the second: with_vae DIT_CKPT VAE_CKPT OUT
with_vae() {
    $PY - "$1" "$2" "$3" <<'PYEOF'
import sys
from intercmdm_core.checkpoint import replace_weights
replace_weights(sys.argv[1], sys.argv[2], "vae", sys.argv[3])
PYEOF
}
# a VAE run with the VAE flags and stage 4's terms (the whole VAE unless FLAG says otherwise; later
# flags, --ckpt-every and --log-every too, win): vae_stage OUT INIT STEPS [FLAG ...]
vae_stage() {
    local out=$1 init=$2 steps=$3
    shift 3
    $PY -m intercmdm_core train-vae --data cmu:$CMU --out "$out" --init "$init" --preset demo \
        --steps $steps --ckpt-every 100 --log-every 10 --device auto --holdout "$HOLDOUT" \
        "${VAE_FLAGS[@]}" "${V6_TERMS[@]}" "$@"
}
# stage 4's decoder stage (the decoder alone, for the DiT's samples): decoder_stage OUT INIT [STEPS
# [FLAG ...]], by default VAE_STEPS steps at the VAE flags' lr without a warm-up
decoder_stage() {
    local out=$1 init=$2 steps=${3:-$VAE_STEPS}
    shift $(($# < 3 ? $# : 3))
    vae_stage "$out" "$init" $steps --set train.vae_acc_weight=$V6_DEC_ACC \
        --set train.vae_decoder_only=true --set train.vae_latent_noise=$V6_DEC_NOISE "$@"
}
# a DiT run with the DiT flags and per-person captions for the symmetric pairs (stage 3 on; later flags
# win): dit_stage OUT VAE INIT STEPS [FLAG ...]
dit_stage() {
    local out=$1 vae=$2 init=$3 steps=$4
    shift 4
    $PY -m intercmdm_core train-dit --data cmu:$CMU --vae "$vae" --init "$init" --out "$out" \
        --steps $steps "${DIT_FLAGS[@]}" --set train.symmetric_own_captions=true "$@"
}
mkdir -p "$RUNS/v3"
if [ ! -f "$RUNS/v3/model.safetensors" ]; then
    git archive "$V3_COMMIT" intercmdm_core/checkpoints/demo | tar -x -C "$RUNS/v3" --strip-components=3
fi
# (a finished stage is not run again: delete its folder under $RUNS to redo it)
if [ ! -f "$RUNS/v4_vae/final/model.safetensors" ]; then
$PY -m intercmdm_core train-vae --data cmu:$CMU --out $RUNS/v4_vae --init $RUNS/v3 --preset demo \
    --steps $VAE_STEPS --ckpt-every 100 --log-every 10 --device auto --holdout "$HOLDOUT" \
    "${VAE_FLAGS[@]}" --set train.vae_decoder_only=true --set train.vae_acc_weight=0.01 \
    --set train.vae_latent_noise=0.3
fi
# 2. the DiT from v3's weights (DIT_STEPS=0 keeps v3's DiT) on the same latents, with the torso-intrusion term (train.intrusion_weight,
#    docs/DESIGN.md "Training data"): the clean latents each prediction implies are decoded by the new VAE,
#    and a joint may come no closer to the other's torso than in the truth
$PY - "$RUNS/v3" "$RUNS/v4_vae/final" "$RUNS/v4_base" "$RIGID" <<'PYEOF'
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
if [ "$DIT_STEPS" -gt 0 ]; then
    if [ ! -f "$RUNS/v4_dit/final/model.safetensors" ]; then
    $PY -m intercmdm_core train-dit --data cmu:$CMU --vae $RUNS/v4_vae/final --init $RUNS/v4_base --out $RUNS/v4_dit \
        --steps $DIT_STEPS "${DIT_FLAGS[@]}"
    fi
    FINAL=$RUNS/v4_dit/final
else
    FINAL=$RUNS/v4_base
fi
# 3. v5: the DiT from v4's weights, v4's flags, on v4's VAE and latents, with the per-person captions of
#    the symmetric CMU pairs (handshake, synchronized walks, squats: data.cmu.PAIR_CAPTIONS) in the data
#    (V5_STEPS=0 ships v4)
if [ "$V5_STEPS" -gt 0 ]; then
    if [ ! -f "$RUNS/v5_dit/final/model.safetensors" ]; then
    dit_stage $RUNS/v5_dit $FINAL $FINAL $V5_STEPS
    fi
    FINAL=$RUNS/v5_dit/final
fi
# 4. v6 (V6=0 ships v5): the whole VAE (encoder too) from v5's, with the metric joint term, the foot
#    term and the pelvis travel term (docs/DESIGN.md "VAE"); v5's DiT continued on its latents with
#    v5's flags; then the decoder alone on those latents with strong latent noise (0.6) and a strong
#    acceleration term (0.3), so that it decodes the DiT's samples, which lie off the encoder's
#    latents, smoothly (model card, "v6")
V6=${V6:-1}
V6_DEC_NOISE=${V6_DEC_NOISE:-0.6}
V6_DEC_ACC=${V6_DEC_ACC:-0.3}
V6_VAE_STEPS=${V6_VAE_STEPS:-1200}
V6_TERMS=(--set train.vae_joint_weight=0.006 --set train.vae_foot_weight=0.03 --set train.vae_travel_weight=0.005)
if [ "$V6" -gt 0 ]; then
    if [ ! -f "$RUNS/v6_vae/final/model.safetensors" ]; then
    vae_stage $RUNS/v6_vae $FINAL $V6_VAE_STEPS --ckpt-every 200 --set train.vae_acc_weight=0.01
    fi
    if [ ! -f "$RUNS/v6_dit/final/model.safetensors" ]; then
    dit_stage $RUNS/v6_dit $RUNS/v6_vae/final $FINAL $V5_STEPS
    fi
    if [ ! -f "$RUNS/v6_dec/final/model.safetensors" ]; then
    decoder_stage $RUNS/v6_dec $RUNS/v6_vae/final
    fi
    with_vae "$RUNS/v6_dit/final" "$RUNS/v6_dec/final" "$RUNS/v6"
    FINAL=$RUNS/v6
fi
# 5. v7 (V7=0 ships v6): v6's DiT continued V7_STEPS steps on v6's latents with stage 3's flags and the
#    CMU pairs weighted V7_PAIRS times salsa in the real batches (train.pairs_weight; model card, "v7")
V7=${V7:-1}
V7_STEPS=${V7_STEPS:-3600}
V7_PAIRS=${V7_PAIRS:-3}
if [ "$V7" -gt 0 ]; then
    if [ ! -f "$RUNS/v7_dit/final/model.safetensors" ]; then
    dit_stage $RUNS/v7_dit $FINAL $FINAL $V7_STEPS --set train.pairs_weight=$V7_PAIRS
    fi
    FINAL=$RUNS/v7_dit/final
fi
# 6. v8 (V8=0 ships v7): v7's DiT trained V8_STEPS steps more with stage 5's flags, the CMU pairs
#    weighted V8_PAIRS times salsa and the synchronized walk 20_05+21_05 in the DiT's data
#    (DIT_HOLDOUT); then the weighted mean of v7's DiT weights and that run's, V8_BLEND of the run's
#    (checkpoint.replace_weights(..., blend=)); the VAE stays v6's (model card, "v8")
V8=${V8:-1}
V8_STEPS=${V8_STEPS:-1800}
V8_PAIRS=${V8_PAIRS:-6}
V8_BLEND=${V8_BLEND:-0.5}
if [ "$V8" -gt 0 ]; then
    if [ ! -f "$RUNS/v8_dit/final/model.safetensors" ]; then
    dit_stage $RUNS/v8_dit $FINAL $FINAL $V8_STEPS --holdout "$DIT_HOLDOUT" --set train.pairs_weight=$V8_PAIRS
    fi
    $PY - "$FINAL" "$RUNS/v8_dit/final" "$RUNS/v8" "$V8_BLEND" <<'PYEOF'
import sys
from intercmdm_core.checkpoint import replace_weights
replace_weights(sys.argv[1], sys.argv[2], "dit", sys.argv[3], blend=float(sys.argv[4]))
PYEOF
    FINAL=$RUNS/v8
fi
# 7. the new-latents candidate (off: V9=1 makes it; not shipped, model card "A new-latents
#    candidate"; stage 8 then trains its decoder, not v8's): (a) the whole VAE
#    from v8's, V9_VAE_STEPS steps with stage 4's terms at lr V9_VAE_LR after a V9_VAE_WARMUP-step
#    warm-up (x0.1 at 80 % and 95 %); (b) v8's DiT on (a)'s latents with stage 6's flags, one run of
#    V9_DIT_STEPS steps per entry of V9_DIT_PAIRS (train.pairs_weight of that run), each from the last;
#    (c) (a)'s decoder alone with stage 4's decoder flags (latent noise V6_DEC_NOISE, acceleration
#    V6_DEC_ACC); (b) and (c) are independent
V9=${V9:-0}
V9_VAE_STEPS=${V9_VAE_STEPS:-6000}
V9_VAE_LR=${V9_VAE_LR:-0.001}
V9_VAE_WARMUP=${V9_VAE_WARMUP:-300}
V9_DIT_STEPS=${V9_DIT_STEPS:-1200}
V9_DIT_PAIRS=${V9_DIT_PAIRS:-"6 2"}
if [ "$V9" -gt 0 ]; then
    if [ ! -f "$RUNS/v9_vae/final/model.safetensors" ]; then
    vae_stage $RUNS/v9_vae $FINAL $V9_VAE_STEPS --ckpt-every 1000 --log-every 20 --set train.vae_acc_weight=0.01 \
        --set train.vae_lr=$V9_VAE_LR --set train.vae_warmup_steps=$V9_VAE_WARMUP
    fi
    INIT=$FINAL
    k=0
    for pw in $V9_DIT_PAIRS; do
        k=$((k + 1))
        if [ ! -f "$RUNS/v9_dit$k/final/model.safetensors" ]; then
        dit_stage $RUNS/v9_dit$k $RUNS/v9_vae/final $INIT $V9_DIT_STEPS --holdout "$DIT_HOLDOUT" \
            --set train.pairs_weight=$pw
        fi
        INIT=$RUNS/v9_dit$k/final
    done
    if [ ! -f "$RUNS/v9_dec/final/model.safetensors" ]; then
    decoder_stage $RUNS/v9_dec $RUNS/v9_vae/final
    fi
    with_vae "$INIT" "$RUNS/v9_dec/final" "$RUNS/v9"
    FINAL=$RUNS/v9
fi
# 8. v9 (V9D=0 ships v8): the decoder of stage 6's (or 7's) checkpoint alone, with stage 4's decoder flags
#    but V9D_STEPS steps at lr V9D_LR after a V9D_WARMUP-step warm-up (x0.1 at 80 % and 95 %); the
#    encoder, and so every latent the DiT was trained on, stays as it was (model card, "v9")
V9D=${V9D:-1}
V9D_STEPS=${V9D_STEPS:-6000}
V9D_LR=${V9D_LR:-0.001}
V9D_WARMUP=${V9D_WARMUP:-300}
if [ "$V9D" -gt 0 ]; then
    if [ ! -f "$RUNS/v9d_dec/final/model.safetensors" ]; then
    decoder_stage $RUNS/v9d_dec "$FINAL" $V9D_STEPS --set train.vae_lr=$V9D_LR \
        --set train.vae_warmup_steps=$V9D_WARMUP
    fi
    with_vae "$FINAL" "$RUNS/v9d_dec/final" "$RUNS/v9d"
    FINAL=$RUNS/v9d
fi
rm -rf intercmdm_core/checkpoints/demo.new
mkdir -p intercmdm_core/checkpoints/demo.new
# $FINAL already carries the clean-up pass's settings of today's code (v4_base was written with them
# above, and train-dit saves the config it ran with)
cp "$FINAL/config.json" "$FINAL/model.safetensors" intercmdm_core/checkpoints/demo.new/
# the bundled model's sampler settings (SamplerConfig.demo(), chosen in the twenty-first session: model
# card, "Sampler settings"); config.json's sampler section may differ from the config stored with the
# weights (checkpoint.TUNABLE)
$PY - intercmdm_core/checkpoints/demo.new/config.json <<'PYEOF'
import json, sys
from intercmdm_core.config import SamplerConfig
d = json.load(open(sys.argv[1]))
s = SamplerConfig.demo()
d["config"]["sampler"].update(steps=s.steps, cfg_scale=s.cfg_scale)
json.dump(d, open(sys.argv[1], "w"), indent=2, sort_keys=True)
PYEOF
[ -f intercmdm_core/checkpoints/demo/MODEL_CARD.md ] && cp intercmdm_core/checkpoints/demo/MODEL_CARD.md intercmdm_core/checkpoints/demo.new/
rm -rf intercmdm_core/checkpoints/demo && mv intercmdm_core/checkpoints/demo.new intercmdm_core/checkpoints/demo
echo "demo checkpoint written to intercmdm_core/checkpoints/demo"
