#!/bin/bash
# Old and new code alternately: `oscd bench detect` on the dev suite's first two scenes, 2 loop repeats,
# run from the repository root. BASE: a git worktree of the old commit (d0a62b7 here), run with its own
# modules first on the path; OUT: where the JSON go; ROUNDS: the pairs' numbers (session 31: "1 2" then "3 4").
: "${BASE:?a git worktree of the old commit}" "${OUT:?a folder}"
ROOT=$(pwd)
for i in ${ROUNDS:-1 2}; do
  (cd $BASE && PYTHONPATH=$BASE $ROOT/.venv/bin/python -c "import sys; sys.argv[0]=\"oscd\"; from flows.cli import main; sys.exit(main())" bench detect --suite dev --limit 2 --loop-repeats 2 --cache /work/cache/bench_update --json $OUT/fps_ab_old$i.json > $OUT/fps_ab_old$i.log 2>&1)
  .venv/bin/oscd bench detect --suite dev --limit 2 --loop-repeats 2 --cache /work/cache/bench_update --json $OUT/fps_ab_new$i.json > $OUT/fps_ab_new$i.log 2>&1
done
