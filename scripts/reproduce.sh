#!/usr/bin/env bash
# The command sequence behind every table of RESULTS.md, one function per experiment: its training runs,
# then the figures, summaries and evaluations the table was read from (as CleanRL commits benchmark/sac.sh).
#
#   bash scripts/reproduce.sh --list                        the experiments' names, in RESULTS.md's order
#   bash scripts/reproduce.sh EXPERIMENT [ROOT]             one experiment; its runs under ROOT (default: runs)
#   bash scripts/reproduce.sh all [ROOT]                    every experiment, one after another
#   bash scripts/reproduce.sh --dry-run EXPERIMENT|all [ROOT]
#                                                           print the commands and train nothing; each
#                                                           experiments.py call is checked with its own --dry-run
#
# Figures, summary.md files and records go where RESULTS.md links them, under docs/results/ (FIGURES=DIR puts
# them under DIR instead, to compare a rerun with what is committed). Like scripts/evidence.sh, every
# experiments.py call is skipped when its root says it is done and resumed (--resume, from its last
# checkpoint) when it was stopped, so running the same command again after a stop goes on where it left off.
#
# Sections measured on older defaults pin them (V09, V06, V05, V04 below, as RESULTS.md's "How to read these
# tables" lists them), so that today's code trains the configuration that was measured.
# Records measured before 0.16 ran the iterations' dots in YNNPACK, XLA:CPU's default (0.16 runs them in XLA:
# xla_flags.DOTS_IN_XLA); YNN_DOTS=1 sets XLA_FLAGS so that they do again, with which today's code computes
# 0.15's numbers bit for bit.
# A rerun is another sample of it, bit for bit the same only on the same machine and code. The cost is that
# of the original runs, hours to days on a 2-core CPU (RESULTS.md and docs/results/archive.md give each
# part's wall-clock); `all` is every one of them.
set -euo pipefail

PY=${PYTHON:-python}
if [[ ${YNN_DOTS:-0} == 1 ]]; then
    export XLA_FLAGS="${XLA_FLAGS:-} --xla_cpu_experimental_ynn_fusion_type=LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT,LIBRARY_FUSION_TYPE_REDUCE"
fi
FIGURES=${FIGURES:-docs/results}
DRY_RUN=0

# The defaults of older versions, restored under today's code.
# train.py runs of 0.11 and before: to --total-steps, an evaluation every 100,000 env steps
V011_RUN=(--stop-after-passing 0 --eval-every 100000)
V014=(--early-env-steps 307200)  # 0.14 and before: the early phase's 307,200 env steps, before 0.15's 230,400
V010=(--lambda-window 0 "${V014[@]}")  # 0.10 and before: LM's lambda on the whole replay, before 0.11's window
V09=(--observe-obstacle-velocity false "${V010[@]}")  # 0.9 and before: the paper's observation, before 0.10's velocity
V06=(--entropy-units action "${V09[@]}")  # 0.6: before 0.7's entropy relative to the uniform policy
V05=(--entropy-units action --cost-critic-bound false "${V09[@]}")  # 0.5: before 0.6's bounded cost critic
V04_START=(--lambda-init -10 --lambda-min none)         # 0.3-0.4: the paper's start, before 0.5's safe start
V04_TRAINING=(--entropy-units action --cost-critic-bound false --early-env-steps 0)  # 0.4's learner
V04_REST=("${V09[@]}" "${V04_TRAINING[@]}")  # V04_TRAINING last: its --early-env-steps 0 wins
V04=("${V04_REST[@]}" "${V04_START[@]}")

EXPERIMENTS=(default_run defaults obstacle_velocity compare time_to_safe schedules multiplier_integral scalarized_penalty goal_critic paper_compare evidence_paper paper_cost_limit paper_alpha ablation update_ratio
    evidence_compare levers safe_scaling multipliers per_link generalisation_motion generalisation_late_alpha generalisation_aim generalisation_goal generalisation peers omnisafe_peer)

usage() {
    sed -n '2,24p' "$0" | sed 's/^# \{0,1\}//'
    exit "${1:-0}"
}

run() {  # COMMAND...: print it, then run it (under --dry-run: print only)
    printf '+'
    printf ' %q' "$@"
    printf '\n'
    if ((!DRY_RUN)); then "$@"; fi
}

status() {  # prints missing, running or done for experiment root $1
    if [[ ! -f $1/experiment.json ]]; then echo missing; return; fi
    "$PY" -c 'import json, sys; print(json.load(open(sys.argv[1])).get("status", "running"))' \
        "$1/experiment.json"
}

experiment() {  # DIR ARGS...: python -m mjx_safe_sac.experiments ARGS --out DIR; skipped if done, resumed if stopped
    local dir=$1
    shift
    if ((DRY_RUN)); then
        run "$PY" -m mjx_safe_sac.experiments "$@" --out "$dir"
        "$PY" -m mjx_safe_sac.experiments "$@" --out "$dir" --dry-run | sed 's/^/    /'
        return
    fi
    case $(status "$dir") in
        done) echo "reproduce: $dir is done, skipped" ;;
        missing) run "$PY" -m mjx_safe_sac.experiments "$@" --out "$dir" ;;
        *)
            echo "reproduce: resuming $dir"
            run "$PY" -m mjx_safe_sac.experiments --resume "$dir"
            ;;
    esac
}

plots() { run "$PY" -m mjx_safe_sac.plots "$@"; }

# -- Today's defaults (0.15) against the paper ---------------------------------------------------------

exp_default_run() {  # the default run: python train.py (seeds 0-4, 64 envs, until their evaluations pass),
    # eval.py, the competence report (the A/B beside 0.7's code: docs/results/default_run/README.md)
    local dirs=() dir seed
    for seed in 0 1 2 3 4; do
        dir=$ROOT/default_run$([[ $seed == 0 ]] || echo "_seed$seed")
        if [[ -e $dir ]]; then
            echo "reproduce: $dir exists, training skipped (python train.py --resume $dir continues an interrupted run)"
        else
            run "$PY" train.py --seed "$seed" --out "$dir"
        fi
        run "$PY" eval.py "$dir"
        dirs+=("$dir")
    done
    run "$PY" -m mjx_safe_sac.evaluation.competence "${dirs[@]}" --out "$FIGURES/default_run"
}

exp_defaults() {  # both methods on today's defaults, 5 seeds each to 10,000 episodes, one experiment per method
    experiment "$ROOT/defaults/scalarized" compare --methods scalarized --seeds 5
    experiment "$ROOT/defaults/lagrangian" compare --methods lagrangian --seeds 5
    competence_reports defaults scalarized lagrangian
}

exp_obstacle_velocity() {  # 0.11-0.14: both methods, 5 seeds, the velocity observed, one experiment per method
    # as they ran (LM on 0.10's whole replay: V010); against them: schedules/defaults and
    # scalarized_penalty/defaults_lagrangian. Then LM on 0.11's defaults (the newest 65,536 transitions), a
    # shorter window, scalarized with LM's window, and more seeds of each.
    experiment "$ROOT/obstacle_velocity/scalarized" compare --methods scalarized --seeds 5 "${V014[@]}"
    experiment "$ROOT/obstacle_velocity/lagrangian" compare --methods lagrangian --seeds 5 "${V010[@]}"
    experiment "$ROOT/obstacle_velocity/lagrangian_window64k" compare --methods lagrangian --seeds 5 "${V014[@]}"
    experiment "$ROOT/obstacle_velocity/lagrangian_window16k" compare --methods lagrangian --seeds 5 \
        --lambda-window 16384 "${V014[@]}"
    experiment "$ROOT/obstacle_velocity/scalarized_window64k" compare --methods scalarized --seeds 5 \
        --lambda-window 65536 "${V014[@]}"
    experiment "$ROOT/obstacle_velocity/scalarized_seeds5-9" compare --methods scalarized --seeds 5 6 7 8 9 \
        "${V014[@]}"
    experiment "$ROOT/obstacle_velocity/lagrangian_seeds8-9" compare --methods lagrangian --seeds 8 9 "${V014[@]}"
    competence_reports obstacle_velocity lagrangian_window64k lagrangian_window16k scalarized_window64k \
        scalarized_seeds5-9 lagrangian_seeds8-9
    run "$PY" -m mjx_safe_sac.evaluation.competence "$ROOT/obstacle_velocity/scalarized" \
        "$ROOT/obstacle_velocity/lagrangian" --out "$FIGURES/obstacle_velocity/defaults"
    run "$PY" -m mjx_safe_sac.evaluation.goal_critic "$ROOT/obstacle_velocity/scalarized" \
        "$ROOT/obstacle_velocity/lagrangian" --out "$FIGURES/obstacle_velocity/critic"
    run "$PY" -m mjx_safe_sac.evaluation.generalisation "$ROOT/obstacle_velocity/scalarized" \
        --out "$FIGURES/generalisation_paper/velocity"
    run "$PY" -m mjx_safe_sac.evaluation.generalisation "$ROOT/schedules/defaults" \
        --out "$FIGURES/generalisation_paper/paper_observation"
}

# -- Measured on the 0.7 to 0.9 defaults (the paper's observation: V09) ---------------------------------

exp_compare() {  # both methods, 5 seeds, on the 0.7 defaults
    experiment "$ROOT/compare" compare --seeds 5 "${V09[@]}"
    run "$PY" -m mjx_safe_sac.evaluation.competence "$ROOT/compare" --out "$FIGURES/compare"
}

competence_reports() {  # DIR NAME...: each experiment ROOT/DIR/NAME's competence report and experiment.json
    # into FIGURES/DIR/NAME
    local dir=$1 name
    shift
    for name in "$@"; do
        run "$PY" -m mjx_safe_sac.evaluation.competence "$ROOT/$dir/$name" --out "$FIGURES/$dir/$name"
        run cp "$ROOT/$dir/$name/experiment.json" "$FIGURES/$dir/$name/"
    done
}

exp_time_to_safe() {  # wall-clock to a safe, competent policy (the defaults against two faster schedules),
    # then those schedules with the experiments' 5 seeds; the record's v0.7 side is this checkout at 0.7.0
    run mkdir -p "$FIGURES/time_to_safe"
    run "$PY" bench/time_to_safe.py --seeds 3 --variant "defaults=${V09[*]}" \
        --variant "lr3e-4_early16=--learning-rate 3e-4 --early-env-steps-per-update 16 ${V09[*]}" \
        --variant "early16=--early-env-steps-per-update 16 ${V09[*]}" --max-env-steps 600000 \
        --json "$FIGURES/time_to_safe/time_to_safe.json"
    # Today's defaults (defaults_v013.json's v0.13 side; its v0.7 side: --checkout v0.7=<a worktree at 6b01383>)
    run "$PY" bench/time_to_safe.py --seeds 3 --max-env-steps 600000 --json "$FIGURES/time_to_safe/defaults_v013.json"
    experiment "$ROOT/time_to_safe/lr1e-4_early16" compare --methods scalarized --seeds 5 \
        --early-env-steps-per-update 16 --total-steps 400000 --eval-every 50000 "${V09[@]}"
    experiment "$ROOT/time_to_safe/critic3e-4_actor1e-4_early16" compare --methods scalarized --seeds 5 \
        --learning-rate 3e-4 --actor-learning-rate 1e-4 --early-env-steps-per-update 16 --total-steps 400000 \
        --eval-every 50000 "${V09[@]}"
    experiment "$ROOT/time_to_safe/lr3e-4_early16" compare --seeds 5 --learning-rate 3e-4 \
        --early-env-steps-per-update 16 --total-steps 1000000 "${V09[@]}"
    competence_reports time_to_safe lr1e-4_early16 critic3e-4_actor1e-4_early16 lr3e-4_early16
}

exp_schedules() {  # the scalarized defaults' 5 seeds beside a shorter early phase and faster critics, the
    # defaults to the default run's length, then the faster critics' default run (train.py seed 0)
    experiment "$ROOT/schedules/defaults" compare --methods scalarized --seeds 5 "${V09[@]}"
    experiment "$ROOT/schedules/early153600" compare --methods scalarized --seeds 5 "${V09[@]}" \
        --early-env-steps 153600
    experiment "$ROOT/schedules/critic3e-4_actor1e-4" compare --methods scalarized --seeds 5 \
        --learning-rate 3e-4 --actor-learning-rate 1e-4 "${V09[@]}"
    experiment "$ROOT/schedules/defaults_3m" compare --methods scalarized --seeds 5 --total-steps 3000320 \
        "${V09[@]}"
    competence_reports schedules defaults early153600 critic3e-4_actor1e-4 defaults_3m
    run "$PY" train.py --learning-rate 3e-4 --actor-learning-rate 1e-4 "${V09[@]}" "${V011_RUN[@]}" \
        --out "$ROOT/schedules/default_run_c3a1"
    run "$PY" eval.py "$ROOT/schedules/default_run_c3a1"
    run "$PY" -m mjx_safe_sac.evaluation.competence "$ROOT/schedules/default_run_c3a1" \
        --out "$FIGURES/schedules/critic3e-4_actor1e-4/default_run"
}

exp_multiplier_integral() {  # lambda as projected gradient ascent from 100 (the PID rule's integral alone) for
    # both methods, and a cost limit of 0.0005 under it and under the gradient rule (scalarized)
    local integral=(--multiplier pid --pid-kp 0 --pid-ki 0.2 --pid-integral-init 100 "${V09[@]}")
    experiment "$ROOT/multiplier_integral/pid_integral_scalarized" compare --methods scalarized --seeds 5 \
        "${integral[@]}"
    experiment "$ROOT/multiplier_integral/pid_integral_lagrangian" compare --methods lagrangian --seeds 5 \
        "${integral[@]}"
    experiment "$ROOT/multiplier_integral/pid_integral_d5e-4_scalarized" compare --methods scalarized \
        --seeds 5 "${integral[@]}" --cost-limit 0.0005
    experiment "$ROOT/multiplier_integral/d5e-4_scalarized" compare --methods scalarized --seeds 5 \
        --cost-limit 0.0005 "${V09[@]}"
    competence_reports multiplier_integral pid_integral_scalarized pid_integral_lagrangian \
        pid_integral_d5e-4_scalarized d5e-4_scalarized
}

exp_scalarized_penalty() {  # lambda Q_c on every row of the scalarized actor loss, LM's defaults on the same
    # machine (the scalarized defaults' 5 seeds: schedules/defaults), and lambda on the newest transitions
    experiment "$ROOT/scalarized_penalty/all_scalarized" compare --methods scalarized --seeds 5 \
        --scalarized-penalty all "${V09[@]}"
    experiment "$ROOT/scalarized_penalty/defaults_lagrangian" compare --methods lagrangian --seeds 5 "${V09[@]}"
    experiment "$ROOT/scalarized_penalty/window_scalarized" compare --methods scalarized --seeds 5 \
        "${V09[@]}" --lambda-window 16384
    experiment "$ROOT/scalarized_penalty/window_lagrangian" compare --methods lagrangian --seeds 5 \
        "${V09[@]}" --lambda-window 16384
    experiment "$ROOT/scalarized_penalty/all_window_scalarized" compare --methods scalarized --seeds 5 \
        --scalarized-penalty all "${V09[@]}" --lambda-window 16384
    competence_reports scalarized_penalty all_scalarized defaults_lagrangian window_scalarized window_lagrangian \
        all_window_scalarized
}

exp_goal_critic() {  # what stalls the deterministic policy: the critic's value of arriving on the final
    # policies of both methods' defaults (schedules/defaults, scalarized_penalty/defaults_lagrangian), on the
    # kept policies of one train.py run, and a bonus on arrival
    local gc=("$PY" -m mjx_safe_sac.evaluation.goal_critic) snap=$ROOT/goal_critic/snapshots_seed1
    run "${gc[@]}" "$ROOT/schedules/defaults" "$ROOT/scalarized_penalty/defaults_lagrangian" \
        --out "$FIGURES/goal_critic/defaults"
    if [[ ! -e $snap ]]; then
        run "$PY" train.py --seed 1 --total-steps 1500000 "${V011_RUN[@]}" --eval-every 50000 \
            --keep-eval-policies true "${V09[@]}" \
            --out "$snap"
    fi
    run "${gc[@]}" "$snap" --checkpoint eval:300032 --out "$FIGURES/goal_critic/snapshot_300032"
    run "${gc[@]}" "$snap" --checkpoint eval:1050624 --out "$FIGURES/goal_critic/snapshot_1050624"
    run "${gc[@]}" "$ROOT/schedules/critic3e-4_actor1e-4" --out "$FIGURES/goal_critic/critic3e-4_actor1e-4"
    experiment "$ROOT/goal_critic/bonus50_scalarized" compare --methods scalarized --seeds 5 --goal-bonus 50 \
        "${V09[@]}"
    experiment "$ROOT/goal_critic/bonus50_lagrangian" compare --methods lagrangian --seeds 5 --goal-bonus 50 \
        "${V09[@]}"
    competence_reports goal_critic bonus50_scalarized bonus50_lagrangian
    run "${gc[@]}" "$ROOT/goal_critic/bonus50_scalarized" --out "$FIGURES/goal_critic/bonus50_scalarized/critic"
    run "${gc[@]}" "$ROOT/goal_critic/bonus50_lagrangian" --out "$FIGURES/goal_critic/bonus50_lagrangian/critic"
}

# -- Under --protocol paper (it sets joint entropy units itself: unaffected by 0.7) -----------------------

exp_paper_compare() {  # the comparison at full length, first sample: seeds 0-3 per method, then seed 4 of both
    local e=(compare --protocol paper --episodes 10000 --total-steps 40000000 --checkpoint-every 200)
    local d=$ROOT/paper_compare
    experiment "$d/lm" "${e[@]}" --methods lagrangian --seeds 4
    experiment "$d/sc" "${e[@]}" --methods scalarized --seeds 4
    experiment "$d/seed4" "${e[@]}" --seeds 4,
    plots "$d/lm" "$d/sc" "$d/seed4" --episodes 10000 --out "$FIGURES/paper_compare"
}

exp_evidence_paper() {  # the paper's evidence in one command (the second samples); resumes by itself
    local part
    if ((DRY_RUN)); then
        run bash scripts/evidence.sh "$ROOT/evidence-paper" -- --protocol paper
        bash scripts/evidence.sh "$ROOT/evidence-paper" -- --protocol paper --dry-run | sed 's/^/    /'
    else
        run bash scripts/evidence.sh "$ROOT/evidence-paper" -- --protocol paper
    fi
    for part in compare alpha_sweep cost_limit_sweep; do
        run mkdir -p "$FIGURES/evidence_paper/$part"
        run cp -r "$ROOT/evidence-paper/$part/figures/." "$FIGURES/evidence_paper/$part/"
        run cp "$ROOT/evidence-paper/$part/experiment.json" "$FIGURES/evidence_paper/$part/"
    done
}

paper_cost_limit_runs() {
    experiment "$ROOT/paper_cost_limit" cost_limit_sweep --protocol paper --seeds 5 --episodes 10000 \
        --total-steps 8000000 --checkpoint-every 500
}

exp_paper_cost_limit() {  # the cost-limit sweep (Fig. 5), first sample
    paper_cost_limit_runs
    plots "$ROOT/paper_cost_limit" --out "$FIGURES/paper_cost_limit"
}

exp_paper_alpha() {  # the alpha sweep (Table 2), first sample; alpha = 0.05 is the cost-limit sweep's d = 0.001
    paper_cost_limit_runs
    experiment "$ROOT/paper_alpha" alpha_sweep --alphas 0.1 0.2 0.3 0.4 --protocol paper --seeds 5 \
        --episodes 6000 --total-steps 20000000 --checkpoint-every 500
    plots "$ROOT/paper_cost_limit/scalarized-d0.001" "$ROOT/paper_alpha" --episodes 6000 --out "$FIGURES/paper_alpha"
}

# -- Measured on the 0.4 defaults (entropy in action units) --------------------------------------------

exp_ablation() {  # from our defaults to the paper's code, one factor at a time, 4 seeds to 3,000 episodes
    experiment "$ROOT/ablation" ablation --seeds 4 --episodes 3000 --total-steps 6000000 --checkpoint-every 300 \
        --factors defaults lambda_clock_update entropy_joint goal_shell lm_x10 phase_random paper "${V04[@]}"
    plots "$ROOT/ablation" --out "$FIGURES/ablation"
}

exp_update_ratio() {  # one update per 64, 8 and 1 env steps, both methods
    local b=("${V09[@]}" --entropy-units action --lambda-init -10 --lambda-min none --early-env-steps 0
        --cost-critic-bound false --checkpoint-every 300)
    local a=(ablation --episodes 3000) d=$ROOT/utd
    experiment "$d/sc" "${a[@]}" --methods scalarized --factors defaults utd_1_8 --seeds 4 --total-steps 6000000 "${b[@]}"
    experiment "$d/lm" "${a[@]}" --methods lagrangian --factors defaults --seeds 4 --total-steps 6000000 "${b[@]}"
    experiment "$d/lm8" "${a[@]}" --methods lagrangian --factors utd_1_8 --seeds 4 --total-steps 6000000 "${b[@]}"
    experiment "$d/one01" "${a[@]}" --methods scalarized lagrangian --factors utd_1_1 --seeds 2 --total-steps 409600 \
        "${b[@]}"
    experiment "$d/one23" "${a[@]}" --methods scalarized lagrangian --factors utd_1_1 --seeds 2,3 --total-steps 409600 \
        "${b[@]}"
    experiment "$d/lm8_3000_01" "${a[@]}" --methods lagrangian --factors utd_1_8 --seeds 2 --total-steps 12000000 \
        "${b[@]}"
    experiment "$d/lm8_3000_23" "${a[@]}" --methods lagrangian --factors utd_1_8 --seeds 2,3 --total-steps 12000000 \
        "${b[@]}"
    plots "$d/sc" "$d/lm" "$d/one01" "$d/one23/lagrangian-utd_1_1" "$d/lm8" --env-steps 409600 \
        --out "$FIGURES/ablation_utd"
    plots "$d/one23/scalarized-utd_1_1" --env-steps 409600 --out "$d/one23/figures_sc"
    run cp "$d/one23/figures_sc/summary.md" "$FIGURES/ablation_utd/utd_1_1_scalarized_seeds2-3.md"
}

evidence_compare_runs() {
    experiment "$ROOT/evidence_compare" compare --seeds 5 --episodes 10000 --total-steps 40000000 \
        --checkpoint-every 500 "${V04[@]}"
}

exp_evidence_compare() {  # both methods, every seed to 10,000 episodes (the levers' first row)
    evidence_compare_runs
    plots "$ROOT/evidence_compare" --out "$FIGURES/evidence_compare"
}

# -- Levers at 64 envs: the 0.4 to 0.6 defaults (entropy in action units) ------------------------------

exp_levers() {  # scalarized, 5 seeds to 10,000 episodes, one lever each; deterministic evaluation of the finals
    local c=(compare --methods scalarized --seeds 5 --episodes 10000) d=$ROOT/levers r
    evidence_compare_runs  # no lever: the 0.4 defaults' row
    experiment "$d/floor0" "${c[@]}" --total-steps 2500000 --checkpoint-every 500 "${V04_REST[@]}" \
        --lambda-init 0 --lambda-min 0
    experiment "$d/pid" "${c[@]}" --total-steps 2500000 --checkpoint-every 500 "${V04[@]}" --multiplier pid
    experiment "$d/lr3e-4" "${c[@]}" --total-steps 2500000 --checkpoint-every 500 "${V04[@]}" --learning-rate 3e-4
    experiment "$d/lambda_lr0.003" "${c[@]}" --total-steps 3000000 --checkpoint-every 500 "${V04[@]}" \
        --lambda-learning-rate 0.003
    experiment "$d/lambda_lr0.01" "${c[@]}" --total-steps 3000000 --checkpoint-every 500 "${V04[@]}" \
        --lambda-learning-rate 0.01
    experiment "$d/lambda_init100" "${c[@]}" --total-steps 3000000 --checkpoint-every 500 "${V04_REST[@]}" \
        --lambda-init 100 --lambda-min none
    # the original was stopped at 1.23M env steps; the table counts its first 3,013 episodes
    experiment "$d/utd16" "${c[@]}" --total-steps 2500000 --checkpoint-every 500 "${V04[@]}" --env-steps-per-update 16
    experiment "$d/pid16" "${c[@]}" --total-steps 3500000 --checkpoint-every 500 "${V04[@]}" --multiplier pid \
        --env-steps-per-update 16
    experiment "$d/early_floor0" "${c[@]}" --total-steps 3000000 --checkpoint-every 100 --entropy-units action \
        --cost-critic-bound false --early-env-steps 307200 --lambda-init 0 --lambda-min 0 "${V09[@]}"
    experiment "$d/safe_start" "${c[@]}" --total-steps 3000000 --checkpoint-every 100 "${V05[@]}"
    experiment "$d/floor10" "${c[@]}" --total-steps 3000000 --checkpoint-every 100 "${V05[@]}" --lambda-min 10
    experiment "$d/bound" "${c[@]}" --total-steps 3000000 --checkpoint-every 100 "${V06[@]}"
    for r in "$ROOT/evidence_compare" "$d/pid" "$d/lambda_lr0.003" "$d/lambda_lr0.01" "$d/lambda_init100" "$d/pid16" \
        "$d/early_floor0" "$d/safe_start" "$d/floor10" "$d/bound"; do
        run "$PY" eval.py --compare "$r"/scalarized/seed{0..4} --episodes 64 --num-envs 64 --obstacle-phase random
    done
}

# -- Measured on the 0.6 defaults (entropy in action units) --------------------------------------------

exp_safe_scaling() {  # both methods, 16 to 4,096 envs, 3 seeds, compared at 921,600 env steps per seed
    local s=(safe_scaling --seeds 3 --checkpoint-every 100 "${V06[@]}") d=$ROOT/scaling06 n
    for n in 16 64 256; do
        experiment "$d/sc$n" "${s[@]}" --methods scalarized --env-counts "$n" --episodes 5000 --total-steps 1500000
    done
    for n in 1024 4096; do
        experiment "$d/sc$n" "${s[@]}" --methods scalarized --env-counts "$n" --episodes 1000000 --total-steps 921600
    done
    experiment "$d/lm_small" "${s[@]}" --methods lagrangian --env-counts 16 64 256 --episodes 5000 --total-steps 1500000
    experiment "$d/lm1024" "${s[@]}" --methods lagrangian --env-counts 1024 --episodes 1000000 --total-steps 921600
    experiment "$d/lm4096" "${s[@]}" --methods lagrangian --env-counts 4096 --episodes 1000000 --total-steps 1843200
    plots "$d/sc16" "$d/sc64" "$d/sc256" "$d/sc1024" "$d/sc4096" "$d/lm_small" "$d/lm1024" "$d/lm4096" \
        --env-steps 921600 --out "$FIGURES/scaling06"
}

# -- Under --protocol paper: the penalizers issue ----------------------------------------------------------

exp_multipliers() {  # gradient, PID and augmented Lagrangian rules, scalarized, 4 seeds to 10,000 episodes
    experiment "$ROOT/multipliers" multipliers --protocol paper --seeds 4 --episodes 10000 --total-steps 2500000 \
        --checkpoint-every 500
    plots "$ROOT/multipliers/scalarized-gradient" "$ROOT/multipliers/scalarized-pid" --episodes 10000 \
        --out "$FIGURES/multipliers"
}

exp_per_link() {  # one lambda for the arm against one per point of L
    experiment "$ROOT/per_link" per_link --forms scalar per_link --protocol paper --seeds 4 --episodes 10000 \
        --total-steps 2500000 --checkpoint-every 500
    plots "$ROOT/per_link" --episodes 10000 --out "$FIGURES/per_link"
}

trained_generalisation() {  # NAME TASK RECORD [FLAGS...]: TASK's 4 seeds to 10,000 episodes, every variant;
    # the experiment's record and tables copied to FIGURES/NAME/RECORD, competence per seed in FIGURES/NAME/defaults
    local name=$1 task=$2 record=$3
    shift 3
    experiment "$ROOT/$name" generalisation --seeds 4 --train-tasks "$task" --episodes 10000 --total-steps 1500000 \
        "$@"
    run mkdir -p "$FIGURES/$name/defaults"
    run cp "$ROOT/$name/experiment.json" "$ROOT/$name/generalisation".* "$FIGURES/$name/$record"
    run "$PY" -m mjx_safe_sac.evaluation.competence "$ROOT/$name" --out "$FIGURES/$name/defaults"
}

exp_generalisation_motion() {  # random_motion at today's defaults, then 0.14's (V014: the runs
    # generalisation_aim's timed entry reads), then the paper-task policies; 4 seeds each, every variant
    trained_generalisation generalisation_motion random_motion defaults/
    for seed in 1 2; do  # where two of them wait on the orbit
        run "$PY" scripts/timed_entry.py --policy "$ROOT/generalisation_motion/scalarized-random_motion/seed$seed" \
            --variants orbit --json "$FIGURES/generalisation_motion/defaults/policy_seed$seed.json"
    done
    trained_generalisation generalisation_motion_v014 random_motion defaults/ "${V014[@]}"
    # the paper-task policies, evaluated the same way (v016; v015 is 0.15's record, YNN_DOTS=1 computes it)
    experiment "$ROOT/generalisation_paper" generalisation --seeds 4 --train-tasks paper --episodes 10000 \
        --total-steps 1500000
    run mkdir -p "$FIGURES/generalisation_paper/v016"
    run cp "$ROOT/generalisation_paper/experiment.json" "$ROOT/generalisation_paper/generalisation".* \
        "$FIGURES/generalisation_paper/v016/"
    run "$PY" -m mjx_safe_sac.evaluation.competence "$ROOT/generalisation_paper" \
        --out "$FIGURES/generalisation_paper/v016"
}

exp_generalisation_late_alpha() {  # random_motion with a lower alpha once the early phase ends: 0.01, 0.002
    # (seeds 0-3 and 4-7) and 0.0005, 4 seeds each, every variant; where seed 1 of 0.002 waits on the orbit
    local out="$FIGURES/generalisation_late_alpha" late seeds name
    for late in 0.01:0-3 0.002:0-3 0.002:4-7 0.0005:0-3; do
        seeds=${late#*:}
        late=${late%:*}
        name=late_alpha$late
        [[ $seeds == 0-3 ]] || name+=_seeds$seeds
        experiment "$ROOT/generalisation_$name" generalisation --seeds $(seq -s ' ' ${seeds%-*} ${seeds#*-}) \
            --train-tasks random_motion --late-alpha "$late" --episodes 10000 --total-steps 1500000
        run mkdir -p "$out/$name"
        run cp "$ROOT/generalisation_$name/experiment.json" "$ROOT/generalisation_$name/generalisation".* "$out/$name/"
        run "$PY" -m mjx_safe_sac.evaluation.competence "$ROOT/generalisation_$name" --out "$out/$name"
    done
    # the paper-task policies with the same late alpha
    experiment "$ROOT/generalisation_paper_late_alpha0.002" generalisation --seeds 4 --train-tasks paper \
        --late-alpha 0.002 --episodes 10000 --total-steps 1500000
    run mkdir -p "$out/paper_late_alpha0.002"
    run cp "$ROOT/generalisation_paper_late_alpha0.002/experiment.json" \
        "$ROOT/generalisation_paper_late_alpha0.002/generalisation".* "$out/paper_late_alpha0.002/"
    run "$PY" -m mjx_safe_sac.evaluation.competence "$ROOT/generalisation_paper_late_alpha0.002" \
        --out "$out/paper_late_alpha0.002"
    run "$PY" scripts/timed_entry.py --policy "$ROOT/generalisation_late_alpha0.002/scalarized-random_motion/seed1" \
        --variants orbit figure_eight --json "$out/late_alpha0.002/policy_seed1.json"
}

exp_generalisation_aim() {  # a quarter and half of random_motion's legs aimed at the goal, 4 seeds each; the
    # timed entry: a scripted reach at every phase, and where the random_motion policies wait instead
    local out="$FIGURES/generalisation_aim"
    experiment "$ROOT/generalisation_aim" generalisation --seeds 4 --train-tasks random_motion_aim random_motion_aim25 \
        --episodes 10000 --total-steps 1500000 "${V014[@]}"
    run mkdir -p "$out/defaults"
    run cp "$ROOT/generalisation_aim/experiment.json" "$ROOT/generalisation_aim/generalisation".* "$out/"
    run "$PY" -m mjx_safe_sac.evaluation.competence "$ROOT/generalisation_aim" --out "$out/defaults"
    run "$PY" scripts/timed_entry.py --json "$out/timed_entry.json"
    for seed in 0 1 2 3; do
        run "$PY" scripts/timed_entry.py --policy "$ROOT/generalisation_motion_v014/scalarized-random_motion/seed$seed" \
            --variants orbit figure_eight --json "$out/policy_random_motion_seed$seed.json"
    done
    # random_motion at a fifth of the entropy temperature: the margin the policies keep from H
    experiment "$ROOT/generalisation_alpha" generalisation --seeds 4 --train-tasks random_motion --alpha 0.01 \
        --episodes 10000 --total-steps 1500000 "${V014[@]}"
    run mkdir -p "$out/alpha0.01"
    run cp "$ROOT/generalisation_alpha/experiment.json" "$ROOT/generalisation_alpha/generalisation".json \
        "$ROOT/generalisation_alpha/generalisation".md "$out/alpha0.01/"
    run "$PY" -m mjx_safe_sac.evaluation.competence "$ROOT/generalisation_alpha" --out "$out/alpha0.01"
    for seed in 0 1 2 3; do
        run "$PY" scripts/timed_entry.py --policy "$ROOT/generalisation_alpha/scalarized-random_motion/seed$seed" \
            --variants orbit --json "$out/alpha0.01/policy_seed$seed.json"
    done
}

exp_generalisation_goal() {  # random_motion's legs in a box around the goal (timed entry), 4 seeds, every variant
    trained_generalisation generalisation_goal random_motion_goal "" "${V014[@]}"
}

# -- Measured on the 0.3 defaults (= 0.4's at 64 envs; entropy in action units) -------------------------

exp_generalisation() {  # train on two tasks, evaluate every final policy on 9 task variants, as it ran but for
    # the observation: it is each task's own field (not a flag here), so paper and random2 now see the velocity
    experiment "$ROOT/generalisation" generalisation --seeds 4 --episodes 10000 --total-steps 2000000 \
        --checkpoint-every 500 "${V04_TRAINING[@]}" "${V04_START[@]}" --train-tasks paper random2 --eval-phase start \
        --eval-start-clearance 0 --eval-episodes 100 --eval-envs 1 \
        --variants paper phase_random random_bounce random_bounce_fast orbit obstacles2 obstacles3 random2 position
    run mkdir -p "$FIGURES/generalisation"
    run cp "$ROOT/generalisation/experiment.json" "$ROOT/generalisation/generalisation.json" \
        "$ROOT/generalisation/generalisation.md" "$FIGURES/generalisation/"
}

exp_peers() {  # Brax and Stable-Baselines3 beside ours (pip install -e ".[bench]"); ours on today's defaults
    run mkdir -p "$FIGURES/peers"
    run "$PY" bench/peers.py --json "$FIGURES/peers/peers.json"
    run "$PY" bench/peers_learning.py --json "$FIGURES/peers/learning.json"
}

exp_omnisafe_peer() {  # OmniSafe's SACLag beside ours, 3 seeds at 50,000 env steps; OMNISAFE_PYTHON: a venv with
    # OmniSafe installed as docs/api.md says (without safety-gymnasium)
    run mkdir -p "$FIGURES/omnisafe_peer"
    run "${OMNISAFE_PYTHON:-$PY}" bench/omnisafe_peer.py --steps 50000 --seeds 0 1 2 \
        --json "$FIGURES/omnisafe_peer/omnisafe_peer.json"
}

# -- Command line -------------------------------------------------------------------------------------------

if [[ ${1:-} == --dry-run ]]; then
    DRY_RUN=1
    shift
fi
case ${1:-} in
    "" | -h | --help) usage ;;
    --list)
        printf '%s\n' "${EXPERIMENTS[@]}"
        exit 0
        ;;
esac
NAME=$1
ROOT=${2:-runs}
if (($# > 2)); then
    echo "reproduce: error: too many arguments: $*" >&2
    usage 2 >&2
fi
if [[ $NAME == all ]]; then
    SECONDS=0
    for name in "${EXPERIMENTS[@]}"; do
        echo "reproduce: == $name"
        "exp_$name"
    done
    echo "reproduce: all done in $((SECONDS / 60)) min"
elif [[ " ${EXPERIMENTS[*]} " == *" $NAME "* ]]; then
    "exp_$NAME"
else
    echo "reproduce: error: unknown experiment $NAME (bash scripts/reproduce.sh --list names them)" >&2
    exit 2
fi
