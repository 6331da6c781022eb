#!/usr/bin/env bash
# Re-make the shipped perception checkpoints and their model-card figures: render the
# datasets (cached under $RUSS_SIM_DATA, default /tmp/russ_sim_data), train both arm
# variants and the B-mode net, then evaluate on held-out renders. ~1.5 h on 2 CPU cores.
# (The shipped forearm net started from the arm net's epoch-2 checkpoint; this script
# starts it from the final arm net, which is one epoch further.)
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
OUT="${1:-/tmp/russ_sim_eval}"
CK="$OUT/checkpoints"
W="$(python -c 'from russ_sim.perception.checkpoint import WEIGHTS_DIR; print(WEIGHTS_DIR)')"
mkdir -p "$CK"
russ-sim train-seg --variant arm --epochs 3
russ-sim train-seg --variant forearm --epochs 1 --loss bce+dice --init-from "$W/unet_vgg16_arm.pt" --out "$CK/forearm_1.pt"
russ-sim train-seg --variant forearm --epochs 1 --loss bce+dice --lr 1e-4 --init-from "$CK/forearm_1.pt" --out "$CK/forearm_2.pt"
russ-sim train-seg --variant forearm --epochs 1 --loss bce+dice --lr 1e-4 --seed 1 --init-from "$CK/forearm_2.pt"
russ-sim train-bmode
russ-sim eval-seg --out "$OUT/eval_seg.json"
russ-sim eval-bmode --out "$OUT/eval_bmode.json"
russ-sim eval-trigger --out "$OUT/eval_trigger.json"
