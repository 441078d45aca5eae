#!/usr/bin/env bash
# The walking pipeline as one command (evidence: ../shared/design/notes-converging-shooting.md
# section 4, strategies 1-3): tracking first (01_track), feasibility restoration in single
# shooting (01f_feasible: the terminal constraints as least-squares residuals; it stops in a
# local minimum 2.5x off tolerance), the same fit over four shooting segments (01n_shooting4:
# boundary states as variables, defects as residuals) and one single-shooting polish
# (02_polish = 01f_feasible again: a feasible point), the paper's cost as a penalty stage over
# four segments (04m_penalty, then 100x the residual weight: 04n_penalty100, whose controls
# already met every constraint in single shooting), then the paper's problem itself with its 90
# terminal constraints held within half the tolerances (06j_band_final: Clarabel QP, central
# differences; it ends on the stall test or at the accuracy limit of its line search, so it runs
# up to three times, each from the previous run's end with a fresh BFGS matrix and trust box,
# until one succeeds: 06k, 06l, NAME:CONFIG:retry). On the staged path that point (06m, 322.8
# J/m) kept its swing ankle plantarflexed (the soleus still active at toe-off), so the chain goes
# on (from scratch 06j ends elsewhere, at 423 J/m, and the stages after it still apply): the left
# plantarflexors' initial activations bounded in a penalty stage (08a_pushoff_cap), ten times the
# paper's cost with that bound (08c_pushoff_cost), the bound's feasibility again (08e), and the
# paper's problem once more with Broyden steps between gradients, a trust box that a short
# step only halves, QPs solved with the controls on their bounds held there, and a stall window
# as long in gradients as 06j's, and B restarted after a short step on fresh derivatives
# (08r_reset_final = 08m_hold_final + bfgs_reset_below; 08s:...:retry repeats it). Per minute on
# 2 workers there: 06j's form 0.3-0.5 J/m, 08g (Broyden steps) ~0.4, 08j (+ the box rule) 0.5,
# 08m (+ held bounds: a QP 7x cheaper) 1.3 at 381 J/m, 0.06 at 366; 08r 31x 08m's gain over the
# same 15 minutes from 08q's 365.67 J/m (1 worker each). Sessions 6-8 ran 06m -> 08a -> 08c ->
# 08e -> 08f (06j) -> 08g -> 08j -> 08m -> 08n, 08q (08m again) -> 08r stage by stage; this exact
# chain from scratch ran once to its end: a walking gait at 478 J/m in 4.0 CPU-hours, another
# local optimum (results/walking, the published result; the path's 363.78 J/m:
# results/walking-staged). Other stages for STAGES=...: the homotopy of a tracking weight
# (02_w1 03_w0.3 04_w0.1 05_w0.03), 01g_band (dead zone), 01m_shooting (two segments),
# 05_restore:01n_shooting4 (feasibility over four segments), 05m_shooting_paper (an SQP over
# four segments), the exact-equality forms 06_paper / 06c / 06d / 06f (each ends on a
# failed line search at a feasible point), 06g_band_clarabel (06h with tol_feasibility 1e-6).
# A stage is NAME or NAME:CONFIG (CONFIG.toml run in BASE_DIR/NAME: one config used twice), or
# NAME:CONFIG:retry (run only when the stage before it did not succeed).
#
#   deploy/walking/chain.sh [BASE_DIR] [-- extra options of gaitopt solve, e.g. --workers 8,
#                                         or of gaitopt coordinator with RUNNER=coordinator]
#
# Each stage is an ordinary run of the product in BASE_DIR/<stage> (default BASE_DIR:
# runs/walking), warm-started from the previous stage's result.json (recorded there as
# x0.npy / x0.json). Run the same command again to continue: a finished stage (result.json
# present) is skipped, an interrupted one (config.toml but no result.json) is resumed with
# --resume from its latest checkpoint, the next one starts fresh. STAGES="01_track 02_w1" limits
# the stages run (the first of them starts from X0, below); CONFIG_DIR (default deploy/walking)
# is where the stage configs are read.
# The first stage starts from X0: "guess" (default: `gaitopt model guess` on the first stage's
# config, static optimisation along the measured half cycle, written once to BASE_DIR/guess.npy), "none" (the problem's
# constant x0) or a path (result.json, RUN_DIR or .npy).
# RUNNER (default "solve": `gaitopt solve`, the coordinator with its own local workers) set to
# "coordinator" runs each stage as the coordinator service alone (`gaitopt coordinator`), for
# workers started as services of their own (`gaitopt worker --connect ENDPOINT`, on this host or
# others: a worker carries on from one stage's run to the next); give the endpoint after --,
# e.g. `RUNNER=coordinator deploy/walking/chain.sh runs/walking -- --listen tcp/127.0.0.1:7463`.
# Stop any time with Ctrl-C / SIGTERM (the running stage checkpoints). `gaitopt ledger BASE_DIR`
# (printed at the end, and any time while it runs) says what each stage cost.
set -euo pipefail
cd "$(dirname "$0")/../.."
runner="${RUNNER:-solve}"
case "$runner" in solve|coordinator) ;; *) echo "chain: RUNNER must be solve or coordinator, got '$runner'" >&2; exit 2 ;; esac
./deploy/setup.sh
base="${1:-runs/walking}"
[ $# -gt 0 ] && shift
[ "${1:-}" = "--" ] && shift
stages="${STAGES:-01_track 01f_feasible 01n_shooting4 02_polish:01f_feasible 04m_penalty 04n_penalty100 06j_band_final 06k:06j_band_final:retry 06l:06j_band_final:retry 08a_pushoff_cap 08c_pushoff_cost 08e:08a_pushoff_cap 08r_reset_final 08s:08r_reset_final:retry}"
x0="${X0:-guess}"
mkdir -p "$base"
if [ "$x0" = "guess" ]; then
    x0="$base/guess.npy"
    # the guess is made on the first stage's model ([gait], e.g. a [gait.contact] table there)
    first_entry="${stages%% *}"
    first_conf="${first_entry#*:}"
    first_conf="${CONFIG_DIR:-deploy/walking}/${first_conf%:retry}.toml"
    [ -f "$first_conf" ] || { echo "chain: no stage config $first_conf" >&2; exit 2; }
    [ -f "$x0" ] || .venv/bin/gaitopt model guess --config "$first_conf" --out "$x0"
elif [ "$x0" = "none" ]; then
    x0=""
fi
# succeeded RESULT_JSON: exit 0 if that stage succeeded, else 1 after printing its message (the
# retry rule below, and the notice after each stage: the chain goes on from a stage's end
# either way, and the user should know when it was not a success)
succeeded() {
    .venv/bin/python - "$1" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
if not r.get("success"):
    print(str(r.get("message") or "no message")[:240])
    sys.exit(1)
PY
}
# contact_check DIR STAGE: the explicit contact step's stability along the stage's x (`gaitopt
# simulate --stability`, ~10 s, kept in DIR/stability.json); a warning where the step
# amplifies perturbations: finite differences there are unreliable and the stages after it
# can stall (README, "Where the mission stands"). It never stops the chain.
contact_check() {
    if [ ! -f "$1/stability.json" ]; then
        .venv/bin/gaitopt simulate --config "$1/config.toml" --controls "$1/result.json" \
            --stability --json > "$1/stability.json.part" 2> /dev/null || true  # (1: a fall; the JSON says)
        if [ -s "$1/stability.json.part" ]; then mv "$1/stability.json.part" "$1/stability.json"
        else rm -f "$1/stability.json.part"; fi
    fi
    .venv/bin/python - "$1" "$2" <<'PY' || true
import json, math, sys
where, stage = sys.argv[1], sys.argv[2]
try:
    st = json.load(open(f"{where}/stability.json"))["stability"]
    feet = st["feet"]
except (OSError, ValueError, KeyError, TypeError):
    print(f"chain: {stage}: contact step not checked (`gaitopt simulate --config {where}/config.toml "
          f"--controls {where}/result.json --stability` says why)", file=sys.stderr)
    sys.exit(0)
# at most how much a perturbation can grow over the unstable samples: exp(rate x their time)
span_s = st["samples"] * st["dt_s"]
gain = {f: math.exp(min(50.0, r["max_growth_per_s"] * r["unstable_fraction"] * span_s))
        for f, r in feet.items()}
bad = {f: r for f, r in feet.items() if gain[f] >= 10.0}
mild = {f: r for f, r in feet.items() if r["max_growth_per_s"] > 0 and f not in bad}
worst = max(r["max_rho"] for r in feet.values())
if bad:
    said = "; ".join(f"{f} foot: spectral radius {r['max_rho']:.3f} at t = {r['at_s']:.3f} s, "
                     f"perturbations grow {r['max_growth_per_s']:.0f}/s" for f, r in bad.items())
    print(f"chain: WARNING: {stage}'s x passes through an unstable explicit contact step ({said}); "
          "finite differences there are unreliable and later stages may stall: a smaller "
          "[gait.contact] b_max or [gait] dt_s keeps the step stable (README)", file=sys.stderr)
else:
    brief = "".join(f"; briefly above 1 on the {f} foot at t = {r['at_s']:.3f} s, where a perturbation "
                    f"grows {gain[f]:.2g}x at most" for f, r in mild.items())
    print(f"chain: {stage}: contact step stable along its x (largest spectral radius {worst:.4f}{brief})",
          file=sys.stderr)
PY
}
prev=""
first=1
for entry in $stages; do
    # the first stage run here starts from X0, every later one from the stage before it
    if [ -n "$prev" ]; then start="$prev/result.json"; elif [ "$first" = 1 ]; then start="$x0"; fi
    first=0
    # NAME:CONFIG runs deploy/walking/CONFIG.toml in BASE_DIR/NAME (one config used twice)
    # NAME:CONFIG:retry runs only when the stage before it did not succeed (a repeat of the
    # final stage from the last one's end)
    stage="${entry%%:*}"
    conf="${entry#*:}"
    retry=""
    case "$conf" in *:retry) conf="${conf%:retry}"; retry=1 ;; esac
    cfg="${CONFIG_DIR:-deploy/walking}/${conf}.toml"
    dir="$base/$stage"
    [ -f "$cfg" ] || { echo "chain: no stage config $cfg" >&2; exit 2; }
    if [ -n "$retry" ] && [ -n "$prev" ] && succeeded "$prev/result.json" > /dev/null; then
        echo "chain: $stage skipped (retry): $prev succeeded" >&2
        continue
    fi
    if [ -f "$dir/result.json" ]; then
        echo "chain: $stage done ($dir/result.json); skipped" >&2
    elif [ -f "$dir/config.toml" ]; then
        echo "chain: $stage interrupted; resuming $dir" >&2
        .venv/bin/gaitopt "$runner" --config "$cfg" --run-dir "$dir" --resume \
            ${start:+--x0-from "$start"} "$@"
    else
        echo "chain: $stage starting in $dir${start:+ from $start}" >&2
        .venv/bin/gaitopt "$runner" --config "$cfg" --run-dir "$dir" \
            ${start:+--x0-from "$start"} "$@"
    fi
    if [ -f "$dir/result.json" ] && ! why=$(succeeded "$dir/result.json"); then
        echo "chain: $stage ended without success ($why); the chain goes on from its end" >&2
    fi
    if [ -f "$dir/result.json" ] && grep -q '^problem = "gait"' "$dir/config.toml" 2> /dev/null; then
        if grep -q '^shooting_nodes = \[ *[0-9]' "$dir/config.toml"; then
            echo "chain: $stage: contact step not checked (a multiple-shooting stage: its x holds states too)" >&2
        else
            contact_check "$dir" "$stage"
        fi
    fi
    prev="$dir"
done
echo "chain: finished; the last stage's result: $prev/result.json (gaitopt report $prev)" >&2
# what it cost, stage by stage (CPU-hours, wall, rollouts, where the CPU went)
.venv/bin/gaitopt ledger "$base" >&2 || echo "chain: no ledger of $base (see above)" >&2
