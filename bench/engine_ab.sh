#!/bin/sh
# A/B of bench/engine.py against a checkout of main, interleaved: main, branch, main, branch
#   sh bench/engine_ab.sh MAIN_SRC THREADS [REPEATS] [ROUNDS] > log   (python on PATH: the venv's)
MAIN=${1:-/work/ci-clone/src}; THREADS=${2:-1}; REPEATS=${3:-5}; ROUNDS=${4:-2}
for round in $(seq "$ROUNDS"); do
  for side in main branch; do
    if [ $side = main ]; then SRC=$MAIN; else SRC=$(dirname "$0")/../src; fi
    echo "== $side round $round ($(uptime))"
    PYTHONPATH=$SRC python bench/engine.py --repeats $REPEATS --threads $THREADS 2>/dev/null | grep -E "gicp|load"
  done
done
