#!/usr/bin/env bash
# Robo-MUTUAL on a LeRobotDataset v3 folder (meta/info.json, data/, videos/): pretrain the visual tower on it,
# cache the goal embeddings, train on VISUAL goals only, then serve the policy (commanded with text or images).
#
#   bash examples/train_lerobot.sh datasets/my_lerobot_dataset runs/my_robot
#
# The agent view is the camera whose name lacks "wrist" / "hand", the wrist view the one that has it; the state
# and action sizes are read from the dataset. The instruction of an episode is its LeRobot task string.
# On GPUs: add --bf16=true to pretrain and --policy.profile=paper to train (the released recipe); on several GPUs
# run pretrain and train under `torchrun --nproc_per_node=N -m robomutual.cli ...`.
set -euo pipefail
DATA=${1:?usage: train_lerobot.sh <LeRobot dataset folder> <output folder>}
OUT=${2:?usage: train_lerobot.sh <LeRobot dataset folder> <output folder>}

# 1. the visual tower, DecisionNCE-T with the recipe that works from random init (--recipe=scratch, the default)
robomutual pretrain --datasets="[$DATA]" --steps=1500 --output_dir="$OUT/pretrain"
# 2. the visual goal of every episode (its first and last frame) and every instruction's embedding
robomutual embed --dataset="$DATA" --encoder_dir="$OUT/pretrain/encoder" --out="$OUT/embeddings.safetensors" \
    --output_dir="$OUT/embed"
# 3. the policy on visual goals only (gap statistics fitted on the embeddings; --gap_stats=... to bring others)
robomutual train --dataset="$DATA" --embeddings="$OUT/embeddings.safetensors" --encoder_dir="$OUT/pretrain/encoder" \
    --policy.train_modality=visual --steps=20000 --output_dir="$OUT/policy"
# 4. to the robot over openpi's protocol (examples/robot_client.py, examples/openpi_robot_client.py)
echo "serve it: robomutual serve --policy=$OUT/policy/checkpoints/last"
