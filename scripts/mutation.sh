#!/usr/bin/env bash
# Mutation testing (mutmut) of the modules the study rests on, each against only the test files that import it.
# Not part of the default suite. mutmut imports the tests once, then forks one child per mutant that runs
# only the tests that reached the mutated function; that is what makes it feasible on 2 cores (a tool that
# starts a fresh interpreter per mutant pays torch's import for every mutant).
#
#   scripts/mutation.sh                 every module below
#   scripts/mutation.sh losses rule     only these (names: losses rule samplers train taps runs)
#   RECHECK=1 scripts/mutation.sh train only the survivors of results/mutation/train.json, after new tests: the
#                                       ones killed now move to its killed count, the rest of it stays
#                                       (RECHECK_UNJUDGED=1 as well: only those results/mutation/why.json
#                                       does not judge)
#   SAMPLE=60 scripts/mutation.sh train a seeded random sample of 60 of the module's mutants (SEED, default 0),
#                                       for a module too slow to run whole here; its summary is
#                                       results/mutation/train-sample.json, scored with a 95% interval
#                                       (with RECHECK=1: that sample's survivors again)
#
# Env: PYTHON   the interpreter with drivekit's stack and mutmut (default .venv/bin/python;
#               pip install -c constraints.txt -e ".[mutation]")
#      OUT      where mutmut's own files go (default mutation-out/<name>/: mutants/*.meta, the run's log)
#      JOBS     mutants tested at once (default 2)
#      SUMMARY  where the per-module summaries go (default results/mutation/<name>.json); the README
#               section is rendered from them: $PYTHON scripts/mutation_report.py readme
# mutmut writes a mutated copy under mutants/, so each module runs in a scratch copy of the tracked files;
# the work tree is never touched.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PY_IN=${PYTHON:-.venv/bin/python}
PY=$(cd "$(dirname "$PY_IN")" && pwd)/$(basename "$PY_IN")
MUTMUT=$(dirname "$PY")/mutmut
[ -x "$MUTMUT" ] || { echo "error: no mutmut beside $PY (pip install -c constraints.txt -e \".[mutation]\")" >&2; exit 2; }
OUT=$(realpath -m "${OUT:-mutation-out}")
SUMMARY=$(realpath -m "${SUMMARY:-results/mutation}")
JOBS=${JOBS:-2}
mkdir -p "$OUT" "$SUMMARY"

# the module, and the test files that import it (fast ones; slow-marked tests never run). Tests that reach
# the module only in a subprocess (tests/distill/test_ddp.py's torchrun ranks) are left out: mutmut switches mutants
# and records coverage inside its own process, so there they would test the unmutated code
declare -A MODULE TESTS
MODULE[losses]=distill/losses.py;             TESTS[losses]="tests/distill/test_losses.py"
MODULE[rule]=datatools/sim/safety_rule.py;    TESTS[rule]="tests/sim/test_rule.py"
MODULE[samplers]=datatools/read/samplers.py;  TESTS[samplers]="tests/read/test_read_dataset.py"
MODULE[train]=distill/train.py;               TESTS[train]="tests/distill/test_train.py tests/distill/test_shared_student.py"
MODULE[taps]=distill/teacher/policy.py;       TESTS[taps]="tests/distill/test_featurize.py tests/distill/test_teacher_model.py"
MODULE[runs]=distill/runs.py;                 TESTS[runs]="tests/distill/test_train.py tests/distill/test_teacher_train.py"
names=("$@")
[ ${#names[@]} -eq 0 ] && names=(losses rule samplers train taps runs)
for name in "${names[@]}"; do
  [ -n "${MODULE[$name]:-}" ] || { echo "error: unknown module '$name' (known: ${!MODULE[*]})" >&2; exit 2; }
done

for name in "${names[@]}"; do
  work=$(mktemp -d)
  git ls-files -z | xargs -0 cp --parents -t "$work"
  # mutmut reads [mutmut] from setup.cfg when pyproject.toml has no [tool.mutmut]; list values one a line
  {
    echo "[mutmut]"
    echo "source_paths ="; for p in schemas datatools distill cli configs; do echo "    $p"; done
    echo "only_mutate = ${MODULE[$name]}"
    echo "also_copy ="; for p in bench docs results scripts README.md; do echo "    $p"; done
    echo "pytest_add_cli_args ="; for a in -p no:cacheprovider -m "not slow"; do echo "    $a"; done
    echo "pytest_add_cli_args_test_selection ="; for t in ${TESTS[$name]}; do echo "    $t"; done
    # torch is not fork-safe behind a fork server here (every child hit its CPU limit); a plain fork of
    # the process that ran the tests is
    echo "process_isolation = fork"
    # a mutant's CPU-time limit: 2 * multiplier * (its tests' measured seconds + constant)
    echo "timeout_multiplier = 3.0"
    echo "timeout_constant = 20.0"
    echo "use_git_change_detection = false"
  } > "$work/setup.cfg"
  mkdir -p "$OUT/$name"
  only=(); recheck=(); sample=(); label=$name
  [ -n "${SAMPLE:-}" ] && label="$name-sample"
  if [ -n "${RECHECK:-}" ]; then
    mapfile -t only < <("$PY" "$ROOT/scripts/mutation_report.py" survivors "$SUMMARY/$label.json" \
                        ${RECHECK_UNJUDGED:+--unjudged})
    recheck=(--recheck-into "$SUMMARY/$label.json")
    echo "== $name: rechecking the ${#only[@]} survivors of $SUMMARY/$label.json"
  fi
  start=$(date +%s)
  if [ -n "${SAMPLE:-}" ] && [ -z "${RECHECK:-}" ]; then
    # first generate every mutant and record which tests reach which function, running none (no name
    # matches, so mutmut stops after that with an error of its own); then draw the sample from the names
    (cd "$work" && env PYTHONPATH="$work" MPLBACKEND=Agg OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 \
        "$MUTMUT" run --max-children "$JOBS" "generate-only-no-such-mutant") > "$OUT/$name/generate.log" 2>&1 || true
    meta="$work/mutants/${MODULE[$name]}.meta"
    [ -f "$meta" ] || { echo "error: $name: mutmut made no mutants (see $OUT/$name/generate.log)" >&2; exit 1; }
    mapfile -t only < <("$PY" "$ROOT/scripts/mutation_report.py" sample "$meta" --n "$SAMPLE" --seed "${SEED:-0}")
    sample=(--sample "$SAMPLE" --seed "${SEED:-0}")
    echo "== $name: a random sample of ${#only[@]} mutants (seed ${SEED:-0})"
  fi
  echo "== $name: ${MODULE[$name]} against ${TESTS[$name]} ($JOBS at once)"
  rc=0
  (cd "$work" && env PYTHONPATH="$work" MPLBACKEND=Agg OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 \
      "$MUTMUT" run --max-children "$JOBS" "${only[@]}") > "$OUT/$name/run.log" 2>&1 || rc=$?
  elapsed=$(( $(date +%s) - start ))
  [ -d "$work/mutants" ] || { echo "error: $name: mutmut made no mutants (see $OUT/$name/run.log)" >&2; exit 1; }
  rm -rf "$OUT/$name/mutants"; mkdir -p "$OUT/$name/mutants"
  (cd "$work/mutants" && find . \( -name '*.meta' -o -name mutmut-stats.json \) -print0 | xargs -0 cp --parents -t "$OUT/$name/mutants")
  (cd "$work" && "$PY" "$ROOT/scripts/mutation_report.py" summarize --name "$label" --module "${MODULE[$name]}" \
      --tests "${TESTS[$name]}" --elapsed "$elapsed" --jobs "$JOBS" --exit-code "$rc" \
      --out "$SUMMARY/$label.json" "${recheck[@]}" "${sample[@]}")
  rm -rf "$work"
done
