#!/usr/bin/env bash
# The test suite's time as BENCHMARKS.md reports it: in a checkout whose .venv .ci/run made,
# drop .pytest_cache (compile cache, kernel builds, auto's measurements: a fresh clone's cold
# start), run `CI=true pytest` with any extra arguments, and print the wall time, the CPU
# seconds (user + system, every core) and the steal time from /proc/stat around it. The
# junit report (per-test seconds) goes to $JUNIT (default suite-time.xml), the log to
# suite-time.log.
#   experiments/time_suite.sh                 # the whole suite
#   experiments/time_suite.sh -m "not slow"   # the quick loop
set -euo pipefail
cd "$(dirname "$0")/.."
rm -rf .pytest_cache
# The tests' caches live in .pytest_cache unless these name others (then not a cold start).
unset JAX_COMPILATION_CACHE_DIR RVGGT_CACHE_DIR
. .venv/bin/activate
ticks=$(getconf CLK_TCK)
read -r _ u1 n1 s1 _ _ q1 sq1 st1 _ < /proc/stat
t1=$(date +%s.%N)
rc=0
CI=true pytest --junitxml="${JUNIT:-suite-time.xml}" "$@" > suite-time.log 2>&1 || rc=$?
read -r _ u2 n2 s2 _ _ q2 sq2 st2 _ < /proc/stat
t2=$(date +%s.%N)
if [ "$rc" -ne 0 ]; then tail -n 40 suite-time.log; else tail -n 1 suite-time.log; fi
python3 -c "print('wall %.0f s, CPU %.0f s, steal %.0f s, exit $rc' % ($t2 - $t1, \
  (($u2 + $n2 + $s2 + $q2 + $sq2) - ($u1 + $n1 + $s1 + $q1 + $sq1)) / $ticks, ($st2 - $st1) / $ticks))"
exit $rc
