#!/bin/bash
# usage: evals.sh <seed>  (run in /work/main, 1 thread): test table, decoded world, grounding on 200 validation episodes
s=$1; export OMP_NUM_THREADS=1; cd /work/main
python evaluate.py --ckpt runs/main/full_s$s/policy.pt --shift all --videos 0 --out results/main/full_s$s > logs/eval_full_s$s.log 2>&1
python evaluate.py --ckpt runs/main/full_s$s/policy.pt --visualize --out results/main/full_s$s > logs/vis_full_s$s.log 2>&1
python evaluate.py --ckpt runs/main/full_s$s/policy.pt --shift standard --episodes 200 --seed 2000000 --videos 0 \
    --out results/validation/steps/full_s${s}_2000 > logs/ground_full_s$s.log 2>&1
echo done $s >> logs/evals.done
