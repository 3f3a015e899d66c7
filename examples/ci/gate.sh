#!/usr/bin/env bash
# The robustness gate of a CI job (github-actions.yml and gitlab-ci.yml run it): a
# small-batch sweep of CONFIG judged by its [expect] rules, then, when a BASELINE
# sweep folder of the same design is given, a comparison with it judged by RULES.
#
#   examples/ci/gate.sh CONFIG OUT [BASELINE RULES]
#
# Writes OUT (the sweep folder), OUT.check.xml and OUT.compare.xml (JUnit reports) and
# OUT-vs-baseline/ (compare.md, compare.parquet, compare.png). Exit code: 0 all
# expectations pass, 1 one failed, 2 bad input (a bad rule, a different design).
set -u
config=$1 out=$2 baseline=${3:-} rules=${4:-}
rc=0
iblf sweep "$config" --out "$out" --overwrite --yes --quiet --check --junit "$out.check.xml" || rc=$?
if [ "$rc" -le 1 ] && [ -n "$baseline" ]; then
  judged=()  # without RULES the comparison is written, not judged
  [ -n "$rules" ] && judged=(--expect "$rules" --junit "$out.compare.xml")
  iblf compare "$baseline" "$out" --out "$out-vs-baseline" "${judged[@]}" \
    || { r=$?; [ "$r" -gt "$rc" ] && rc=$r; }
fi
exit "$rc"
