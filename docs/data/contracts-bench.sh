#!/bin/bash
# Issue 25 acceptance: the benches of two builds (OLD, NEW: absolute paths of folders holding buffer-server and
# learner, each in a target/release/ of a checkout with .deps/), interleaved old, new, old, new,
# each bench with its own baseline in the same run. Output: one JSON per run in OUTD.
set -u
OLD=${OLD:?the binaries before the change} NEW=${NEW:?the new binaries, e.g. target/release} OUTD=${OUTD:-/tmp/contracts-bench}; mkdir -p $OUTD
cd "$(dirname "$0")/../.."
for round in 1 2; do
  for side in old new; do
    B=$OLD; [ $side = new ] && B=$NEW
    for what in ipc ingest store; do
      $B/buffer-server bench $what > $OUTD/$what-$side-$round.json 2> $OUTD/$what-$side-$round.err
    done
    $B/buffer-server bench open --open-steps 100000 --rounds 3 > $OUTD/open-$side-$round.json 2> $OUTD/open-$side-$round.err
    $B/learner bench --preset tiny --input corridor --steps 20 > $OUTD/learner-$side-$round.json 2> $OUTD/learner-$side-$round.err
  done
done
echo done
