#!/usr/bin/env bash
# Everything this 2-core machine runs in the background, in two lanes of one thread each, niced,
# resumable: run it again after a restart; finished work is never redone and a running lane is
# left alone.
#
#   lane 1  the Push-T paper-protocol table (#25): scripts/paper-compare.sh
#   lane 2  the consistency student and its real-time-chunking rows (#26: scripts/rtc-table.sh
#           student, then grid), the prefix-trained DP-C and its grid (rtc-table.sh trained),
#           then the robomimic datasets (scripts/robomimic-data.sh) and the robomimic tables
#           (#23), the multimodal mh ones first
#
#   scripts/background.sh;  tail -f runs/lane2.log runs/compare/*/run.log
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/paper-compare.sh configs/compare/pusht-paper.toml

pidfile=runs/lane2.pid
if [ -f "$pidfile" ] && kill -0 "$(cat "$pidfile")" 2>/dev/null; then
  echo "lane 2 is running (pid $(cat "$pidfile")); log: runs/lane2.log"
  exit 0
fi
robomimic_plans=(
  configs/compare/robomimic-can-mh.toml
  configs/compare/robomimic-square-mh.toml
  configs/compare/robomimic-transport-mh.toml
  configs/compare/robomimic-can-ph.toml
  configs/compare/robomimic-square-ph.toml
  configs/compare/robomimic-transport-ph.toml
  configs/compare/robomimic-can-image.toml
)
# Waits while the process of a pid file lives.
wait_for() {
  while [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; do sleep 60; done
}
lane2() {
  scripts/rtc-table.sh student
  wait_for runs/rtc/student.pid
  [ -f runs/rtc/cp-student/eval/eval.json ] || { echo "the student stopped unfinished; see runs/rtc/student.log"; exit 1; }
  scripts/rtc-table.sh grid
  wait_for runs/rtc/grid.pid
  scripts/rtc-table.sh trained
  wait_for runs/rtc/trained.pid
  nice -n 10 scripts/robomimic-data.sh
  for p in "${robomimic_plans[@]}"; do
    out=runs/compare/$(basename "$p" .toml)
    scripts/paper-compare.sh "$p"
    sleep 5
    wait_for "$out/run.pid"
    # compare prints "Wrote …/summary.md" last when every run of the plan has finished.
    tail -n 1 "$out/run.log" 2>/dev/null | grep -q '^Wrote' || { echo "$p stopped unfinished; see $out/run.log"; exit 1; }
  done
}
mkdir -p runs
( trap '' HUP; echo "$BASHPID" > "$pidfile"; echo "== $(date -u +%FT%TZ) $(git rev-parse --short HEAD)"; lane2; rm -f "$pidfile" ) >> runs/lane2.log 2>&1 < /dev/null &
echo "started lane 2 (pid $!); log: runs/lane2.log"
