#!/usr/bin/env bash
# The recorded runs of docs/multicam.md, into bench/results/multicam-<date>/ (index.md at the end).
#   bash bench/multicam_record.sh [SECONDS]
# Before each invocation it waits (at most 90 s) for the 1-minute load average to fall below
# 1.0; every run records the load before and after it whatever it was.
set -u
cd "$(dirname "$0")/.."
secs=${1:-12}
out=bench/results/multicam-$(date -u +%Y-%m-%d)
mkdir -p "$out"
py=.venv/bin/python
wait_quiet() {
  for _ in $(seq 1 18); do
    awk '{exit !($1 < 1.0)}' /proc/loadavg && return 0
    sleep 5
  done
  echo "still loaded: $(cut -d' ' -f1-3 /proc/loadavg)"
}
run() {
  name=$1; shift
  wait_quiet
  echo "== $name $(date -u +%H:%M:%S) load $(cut -d' ' -f1-3 /proc/loadavg)"
  $py bench/multicam.py --seconds "$secs" --out "$out/$name.json" "$@" 2>&1 | grep -v "simulate dynamic"
}
# 4 cameras by the bench's sender (0.4 core where replay --cams takes ~1.1): one thread (the default),
# a thread per camera and a daemon process per camera (the workers' proxy), side by side.
run 4cams-s3-layouts --cams 4 --strides 3 --threads both --processes both --repeat 3 --idle-rss ''
# 4 cameras, the model's stride: one thread (the default) beside a thread per camera, by the
# replay report (flexstate replay --cams) and the independent subscriber.
run 4cams-s3-replay --cams 4 --strides 3 --threads both --sender replay-cams --repeat 3 --idle-rss ''
# A neighbour's flood of 1x1 frames on cam3, as fast as one sender goes.
run 4cams-s3-flood --cams 4 --strides 3 --threads both --flood 0 --repeat 3 --idle-rss ''
# 2 cameras, every frame.
run 2cams-s1 --cams 2 --strides 1 --threads both --repeat 3 --idle-rss ''
# 1 camera, every frame: the default beside --busy-poll (the README's advice); memory.
run 1cam-s1 --cams 1 --strides 1 --busy-poll both --repeat 3 --idle-rss 1,2,4
$py bench/multicam_index.py "$out"
