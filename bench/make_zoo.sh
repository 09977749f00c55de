#!/usr/bin/env bash
# How the shipped default models in models/flexstate/io/zoo/ were made (rerun to remake them).
#   bash bench/make_zoo.sh [WORKDIR]
# Training data: simulated, several lab setups (one per seed) so the model is not tied to one
# camera and cloth; held-out test data: setups the model never saw (other seeds), as in the demo.
set -euo pipefail
W=${1:-out/zoo}
F="${FLEXSTATE:-flexstate}"   # e.g. FLEXSTATE=.venv/bin/flexstate PYTHON=.venv/bin/python
mkdir -p "$W"
sim() {  # scenario seed outdir args...
  local sc=$1 seed=$2 out=$3; shift 3
  [ -f "$out/manifest.json" ] || $F simulate "$sc" -o "$out" --seed "$seed" --quiet "$@"
}
merge() {  # dest src... : one dataset from several setups (file names prefixed by the setup)
  local dest=$1; shift
  rm -rf "$dest"
  for src in "$@"; do
    for f in "$src"/*/*.avi; do
      local action; action=$(basename "$(dirname "$f")")
      mkdir -p "$dest/$action"
      ln -s "$(realpath "$f")" "$dest/$action/$(basename "$src")_$(basename "$f")"
    done
  done
}
for s in 11 12 13; do sim dynamic $s "$W/d$s" -n 14; done
for s in 21 22; do sim dynamic $s "$W/d$s" -n 8; done
for s in 11 12; do sim static $s "$W/s$s" --per-class good_fold=6,bad_fold=6; done
sim static 21 "$W/s21" --per-class good_fold=5,bad_fold=5
merge "$W/dynamic-train" "$W/d11" "$W/d12" "$W/d13"
merge "$W/dynamic-test" "$W/d21" "$W/d22"
merge "$W/static-train" "$W/s11" "$W/s12"
Z=models/flexstate/io/zoo
$F train "$W/dynamic-train" -o "$Z/dynamic.flexmodel" --preset dynamic --json > "$W/dynamic-train.json"
$F train "$W/static-train" -o "$Z/static.flexmodel" --preset static --json > "$W/static-train.json"
$F classify "$Z/dynamic.flexmodel" "$W"/dynamic-test/*/*.avi --json > "$W/dynamic-test.jsonl"
$F classify "$Z/static.flexmodel" "$W"/s21/*/*.avi --json > "$W/static-test.jsonl"
echo "wrote $Z/dynamic.flexmodel $Z/static.flexmodel; held-out results in $W/*-test.jsonl"
"${PYTHON:-python}" bench/zoo_card.py dynamic "$W"
"${PYTHON:-python}" bench/zoo_card.py static "$W"
