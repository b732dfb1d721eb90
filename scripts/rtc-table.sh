#!/usr/bin/env bash
# The real-time-chunking table of docs/SERVING.md (issue #26), resumable across sittings: each
# stage runs in the background, niced, on one thread, with a frozen copy of the release binary,
# and never redoes finished work (training resumes from its last checkpoint; the grid skips the
# cells whose eval.json exists).
#
#   scripts/rtc-table.sh student   the consistency student: the EDM teacher (pusht-edm-cpu, 8000
#                                  steps) into runs/rtc/edm-teacher, then the student
#                                  (pusht-cp-cpu, 8000 steps) into runs/rtc/cp-student
#   scripts/rtc-table.sh grid      `diffpolicy bench execution`: d = 0..4 x sync/async/rtc/
#                                  rtc-inpaint, 50 episodes each, DDIM-10 and DDPM-100 on the DP-C
#                                  checkpoint of the paper-protocol run (runs/rtc/dpc-seed42-step12000.safetensors), then cm-1 and cm-3 on
#                                  the student once it has finished; table in runs/rtc/grid
#
#   scripts/rtc-table.sh trained   training-time prefix conditioning: the grid's DP-C checkpoint
#                                  fine-tuned (train.init_weights) for 3000 steps of pusht-dp-cpu
#                                  with policy.prefix_conditioning (max_delay 4, probability 0.5)
#                                  into runs/rtc/dp-prefix, then its grid (sync, async,
#                                  rtc-inpaint, rtc-trained; DDIM-10 and DDPM-100) in
#                                  runs/rtc/grid-trained
#
#   tail -f runs/rtc/<stage>.log
set -euo pipefail
cd "$(dirname "$0")/.."
stage=${1:?usage: scripts/rtc-table.sh student|grid|trained}
case "$stage" in student|grid|trained) ;; *) echo "unknown stage $stage (student, grid or trained)" >&2; exit 2;; esac
mkdir -p runs/rtc/.bin
pidfile=runs/rtc/$stage.pid
if [ -f "$pidfile" ] && kill -0 "$(cat "$pidfile")" 2>/dev/null; then
  echo "already running (pid $(cat "$pidfile")); log: runs/rtc/$stage.log"
  exit 0
fi
source scripts/env.sh
use_cached_build
cargo build --release -p diffpolicy-cli
bin=runs/rtc/.bin/diffpolicy-$stage
cp "$CARGO_TARGET_DIR/release/diffpolicy" "$bin.tmp" && mv "$bin.tmp" "$bin"
cpu=$(lscpu | sed -n 's/^Model name: *//p' | head -1)
rev=$(git rev-parse --short HEAD)
S="--set train.eval_every=2000 --set train.checkpoint_every=500 --set train.threads=1"
student() {
  if [ ! -f runs/rtc/edm-teacher/eval/eval.json ]; then
    nice -n 10 "$bin" train --preset pusht-edm-cpu --out runs/rtc/edm-teacher --resume --eval --set train.steps=8000 $S
  fi
  if [ ! -f runs/rtc/cp-student/eval/eval.json ]; then
    nice -n 10 "$bin" train --preset pusht-cp-cpu --out runs/rtc/cp-student --resume --eval --set train.steps=8000 $S \
      --set 'policy.consistency.teacher_checkpoint="runs/rtc/edm-teacher/checkpoints/latest.safetensors"'
  fi
}
grid() {
  dpc=runs/rtc/dpc-seed42-step12000.safetensors
  [ -f "$dpc" ] || { echo "no DP-C checkpoint at $dpc (a copy of runs/compare/pusht-paper/dp-c/seed-42 at step 12000)" >&2; exit 1; }
  student=runs/rtc/cp-student/checkpoints/latest.safetensors
  if [ -f runs/rtc/cp-student/eval/eval.json ]; then
    nice -n 10 "$bin" bench execution --checkpoint "$dpc" --checkpoint "$student" --samplers ddim-10,ddpm-100,cm-1,cm-3 --threads 1 --out runs/rtc/grid
  else
    nice -n 10 "$bin" bench execution --checkpoint "$dpc" --samplers ddim-10,ddpm-100 --threads 1 --out runs/rtc/grid
    echo "the student has not finished (scripts/rtc-table.sh student); its rows wait"
  fi
}
trained() {
  if [ ! -f runs/rtc/dp-prefix/eval/eval.json ]; then
    nice -n 10 "$bin" train --preset pusht-dp-cpu --out runs/rtc/dp-prefix --resume --eval --set train.steps=3000 $S \
      --set 'train.init_weights="runs/rtc/dpc-seed42-step12000.safetensors"' \
      --set 'policy.prefix_conditioning={ max_delay = 4, probability = 0.5 }'
  fi
  nice -n 10 "$bin" bench execution --checkpoint runs/rtc/dp-prefix/checkpoints/latest.safetensors --samplers ddim-10,ddpm-100 \
    --strategies sync,async,rtc-inpaint,rtc-trained --threads 1 --out runs/rtc/grid-trained
}
( trap '' HUP; echo "$BASHPID" > "$pidfile"; echo "== $(date -u +%FT%TZ) $rev $cpu"; "$stage"; rm -f "$pidfile" ) >> "runs/rtc/$stage.log" 2>&1 < /dev/null &
echo "started $stage (pid $!); log: runs/rtc/$stage.log"
