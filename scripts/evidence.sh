#!/usr/bin/env bash
# The paper's evidence at full length, as one command: the comparison (10,000 episodes per seed), the
# alpha sweep (Table 2, 6,000 episodes) and the cost-limit sweep (Fig. 5, 10,000 episodes), 5 seeds each,
# then their figures and tables.
#
#   bash scripts/evidence.sh [ROOT] [-- EXTRA FLAGS FOR EVERY EXPERIMENT, e.g. --protocol paper]
#
# Run it again after a stop (a closed session, Ctrl-C): finished experiments are skipped and the
# interrupted one resumes from its checkpoints (`experiments.py --resume`). Each experiment's wall-clock,
# per configuration, is in ROOT/NAME/experiment.json; the end of a run and `-- --dry-run` print each part's
# finished configurations and their wall-clock summed over sittings (what a stopped sitting trained after a
# configuration's last checkpoint is trained again, and counted once). The step caps are set so that every
# seed can reach its episode count (LM's, large alpha's and d = 0.1's episodes run long); RESULTS.md
# estimates the cost.
#
# alpha = 0.05 and d = 0.001 are the defaults' values and the paper protocol's, so the sweeps' rows for them
# are the comparison's scalarized runs (ROOT/compare/scalarized, cut to each sweep's episode count in its
# figures) rather than the same configuration trained twice more.
set -euo pipefail

ROOT=${1:-runs/evidence}
shift || true
if [[ ${1:-} == "--" ]]; then shift; fi
EXTRA=("$@")
PY=${PYTHON:-python}
DRY_RUN=0  # --dry-run among the flags: list the plans, train nothing
for f in "${EXTRA[@]}"; do
    case $f in
        --alpha | --alpha=* | --cost-limit | --cost-limit=*)
            echo "evidence: error: $f: alpha and the cost limit are what the sweeps vary; give neither" >&2
            exit 2
            ;;
    esac
done
if [[ " ${EXTRA[*]} " == *" --dry-run "* ]]; then DRY_RUN=1; fi

status() {  # prints missing, running or done for experiment root $1
    if [[ ! -f $1/experiment.json ]]; then echo missing; return; fi
    "$PY" -c 'import json, sys; print(json.load(open(sys.argv[1])).get("status", "running"))' \
        "$1/experiment.json"
}

experiment() {  # NAME ARGS...: start, resume or skip the experiment rooted at ROOT/NAME
    local dir="$ROOT/$1"
    shift
    case $(status "$dir") in
        done) echo "evidence: $dir is done, skipped" ;;
        missing) "$PY" -m mjx_safe_sac.experiments "$@" "${EXTRA[@]}" --checkpoint-every 500 --out "$dir" ;;
        *)
            echo "evidence: resuming $dir"
            if ((!DRY_RUN)); then "$PY" -m mjx_safe_sac.experiments --resume "$dir"; fi
            ;;
    esac
}

wall_clock() {  # each part's finished configurations and their wall-clock, summed over sittings
    "$PY" - "$ROOT" compare alpha_sweep cost_limit_sweep <<'END'
import json, sys
from pathlib import Path

root, total = Path(sys.argv[1]), 0.0
for name in sys.argv[2:]:
    path = root / name / "experiment.json"
    if not path.is_file():
        print(f"evidence: {name}: not started")
        continue
    configs = json.loads(path.read_text())["configurations"]
    done = [c for c in configs if c.get("status") == "done"]
    seconds = sum(float(c["wall_clock_s"]) for c in done)
    total += seconds
    print(f"evidence: {name}: {len(done)}/{len(configs)} configurations done, {seconds:,.0f} s")
print(f"evidence: {total:,.0f} s ({total / 3600:.1f} h) of wall-clock in the finished configurations, summed"
      " over sittings (a running one's is not counted)")
END
}

SECONDS=0
experiment compare compare --seeds 5 --episodes 10000 --total-steps 40000000
experiment alpha_sweep alpha_sweep --alphas 0.1 0.2 0.3 0.4 --seeds 5 --episodes 6000 --total-steps 20000000
experiment cost_limit_sweep cost_limit_sweep --cost-limits 0.1 0.01 0.0001 --seeds 5 --episodes 10000 \
    --total-steps 8000000
if ((DRY_RUN)); then wall_clock; exit 0; fi
sweep_figures() {  # NAME EPISODES VALUE_DIR: a sweep's figures, the compare's scalarized runs as its
    # VALUE_DIR row unless the sweep trained that value itself (a root started before the sweeps skipped it)
    local inputs=("$ROOT/$1")
    [[ -d $ROOT/$1/$3 ]] || inputs=("$ROOT/compare/scalarized" "${inputs[@]}")
    "$PY" -m mjx_safe_sac.plots "${inputs[@]}" --episodes "$2" --out "$ROOT/$1/figures"
}
"$PY" -m mjx_safe_sac.plots "$ROOT/compare" --out "$ROOT/compare/figures"
sweep_figures alpha_sweep 6000 scalarized-alpha0.05
sweep_figures cost_limit_sweep 10000 scalarized-d0.001
echo "evidence: done in $((SECONDS / 60)) min this session; figures and summary.md under $ROOT/*/figures"
wall_clock
