#!/usr/bin/env bash
# shellcheck source-path=SCRIPTDIR
# Run the paper's experiment live: the simulated arm, the observer, the controller and the
# recorder, for the whole move plus settling; then stop them all and print the tracking and
# estimation summary read back from the recorded bag (--no-sim: the observer and the recorder
# on a real arm's joint_states). Sets up .venv on first use.
# Exit 0 on a clean run (also when stopped early with Ctrl-C), 2 on bad usage, 1 when a process
# died early, did not stop cleanly, or the bag is missing.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PROG=launch.sh
TOPICS=(/joint_states /joint_states_true /joint_states_estimated /effort_controller/commands
        /desired_joint_states /diagnostics)
SETTLE=4          # seconds after the end of the move before the default stop
NODE_STOP_WAIT=5  # seconds a node gets to stop on SIGINT before SIGTERM
BAG_STOP_WAIT=15  # seconds the recorder gets to close the bag on SIGINT before SIGTERM
KILL_WAIT=2       # seconds between SIGTERM and SIGKILL
READY_WAIT=30     # seconds the recorder gets to subscribe before the arm starts

usage() {
  cat <<EOF
usage: scripts/launch.sh [--duration S] [--record BAG] [--params FILE] [--estimator E]
                         [--max-error DEG] [--no-sim [--control] [--allow-shipped-urdf]]
                         [--composed [--handoff H]] [--lockstep] [-- ROS_ARGS...]

Start sim_arm_node, observer_node, controller_node and record_bag (topics: ${TOPICS[*]}),
each with --ros-args --params-file FILE; stop them after S seconds or on Ctrl-C; print the
tracking and estimation summary of the bag and each node's final counters. The nodes die with
this script, even when it is SIGKILLed; SIGHUP stops the run like Ctrl-C.

  --duration S    seconds to run (default: move_start + move_duration of FILE + $SETTLE s)
  --record BAG    bag folder to create (default: bags/run-YYYYmmdd-HHMMSS in the checkout)
  --params FILE   parameter file (default: config/manip_observer.yaml); repeated, the files
                  apply in order, an overlay after its base (config/underwater.yaml, then
                  config/underwater_model.yaml: the water in the model too)
  --estimator E   the observer's estimator: observer | filtered_diff | kalman | levant |
                  full_order | model_kf (default: from FILE). kalman's default S is for
                  replay: live it needs kalman_gains >= 50 at the default gains (a FILE)
  --max-error DEG fail (exit 1) when a joint's largest tracking error exceeds DEG (default 2;
                  a command within 1 % of an effort limit fails the run too)
  --no-sim        no simulated arm: estimates only, observer_node and record_bag on a real
                  arm's joint_states in the caller's ROS domain, no command sent; records
                  /joint_states, /joint_states_estimated, /diagnostics (and
                  /effort_controller/commands with effort_source: command), as remapped; the
                  summary gives counts, rejections and rates; the run fails without an
                  estimate, on a watchdog ERROR or a rate below 90 %. Refuses the shipped
                  PUMA URDF (urdf_path ''): write your arm's file with configure_arm
  --control       with --no-sim: controller_node too, which drives the arm through
                  effort_controller/commands (tracking taken on the measured positions)
  --allow-shipped-urdf
                  with --no-sim: accept the shipped PUMA URDF (a simulated PUMA started apart)
  -- ROS_ARGS     the rest goes to every node (not the recorder) as ROS arguments, after
                  --params-file FILE, e.g. -- --ros-args -r joint_states:=/arm/joint_states;
                  the recorder and the summary take the remapped names. A plain -p NAME:=V
                  overrides FILE's /** value, not one in a node's section: -p NODE:NAME:=V
  --lockstep      the arm owns the clock: /clock at each sample and control tick, every node
                  on use_sim_time, the arm advancing past a tick only once the controller has
                  acknowledged it (the same run on any machine, at whatever speed it allows);
                  --duration is simulated time
  --composed      the nodes in one process (run_composed, one single-threaded executor)
                  instead of one process each; the recorder stays a process of its own
  --handoff H     with --composed: topic | memory, how the estimates reach the controller
                  (run_composed --handoff; default memory)

Environment: ROS_AUTOMATIC_DISCOVERY_RANGE defaults to LOCALHOST and ROS_DOMAIN_ID to a random
domain in 0-101 (an isolated simulated run); with --no-sim both stay the caller's (ROS's
defaults, domain 0 and SUBNET, when unset). Node logs go to a temporary folder, kept and named
when a run fails.
EOF
}

bad_usage() {
  echo "$PROG: $*" >&2
  exit 2
}

DURATION=''
BAG=''
PARAMS_FILES=()   # --params, in order (default: config/manip_observer.yaml)
ESTIMATOR=''
MAX_ERROR='2'
NO_SIM=0
CONTROL=0
ALLOW_SHIPPED=0
EXTRA=()
COMPOSED=0
HANDOFF=''
LOCKSTEP=0
LOCKSTEP_SLOWDOWN=10   # a lockstep run may take this many times its simulated duration
while [ $# -gt 0 ]; do
  case "$1" in
    -h|--help) usage; exit 0 ;;
    --no-sim) NO_SIM=1; shift; continue ;;
    --control) CONTROL=1; shift; continue ;;
    --allow-shipped-urdf) ALLOW_SHIPPED=1; shift; continue ;;
    --) shift; EXTRA=("$@"); break ;;
    --composed) COMPOSED=1; shift; continue ;;
    --lockstep) LOCKSTEP=1; shift; continue ;;
    --duration|--record|--params|--estimator|--max-error|--handoff)
      [ $# -ge 2 ] || bad_usage "$1: expects a value"
      case "$1" in
        --duration) DURATION="$2" ;;
        --record) BAG="$2" ;;
        --params) PARAMS_FILES+=("$2") ;;
        --estimator) ESTIMATOR="$2" ;;
        --max-error) MAX_ERROR="$2" ;;
        --handoff) HANDOFF="$2" ;;
      esac
      shift 2 ;;
    *) bad_usage "unknown argument '$1' (see --help)" ;;
  esac
done
if [ -n "$MAX_ERROR" ] && ! [[ "$MAX_ERROR" =~ ^([0-9]+\.?[0-9]*|\.[0-9]+)$ ]]; then
  bad_usage "--max-error $MAX_ERROR: not a number of degrees"
fi
if [ -n "$DURATION" ] && ! [[ "$DURATION" =~ ^([0-9]+\.?[0-9]*|\.[0-9]+)$ ]]; then
  bad_usage "--duration $DURATION: not a number of seconds"
fi
[ ${#PARAMS_FILES[@]} -gt 0 ] || PARAMS_FILES=("$ROOT/config/manip_observer.yaml")
for f in "${PARAMS_FILES[@]}"; do
  if ! [ -f "$f" ] || ! [ -r "$f" ]; then
    bad_usage "--params $f: no such readable file"
  fi
done
PARAMS="$(IFS=,; echo "${PARAMS_FILES[*]}")"   # for the messages
if [ -n "$ESTIMATOR" ] && ! [[ "$ESTIMATOR" =~ ^[A-Za-z_][A-Za-z0-9_]*$ ]]; then
  bad_usage "--estimator $ESTIMATOR: not an estimator name"
fi
if [ -n "$HANDOFF" ] && { [ "$COMPOSED" = 0 ] || ! [[ "$HANDOFF" =~ ^(topic|memory)$ ]]; }; then
  bad_usage "--handoff $HANDOFF: topic or memory, with --composed"
fi
if [ "$LOCKSTEP" = 1 ] && { [ "$NO_SIM" = 1 ] || [ "$COMPOSED" = 1 ]; }; then
  bad_usage "--lockstep: the simulated arm's own processes only (not with --no-sim or --composed)"
fi
if [ "$NO_SIM" = 0 ] && { [ "$CONTROL" = 1 ] || [ "$ALLOW_SHIPPED" = 1 ]; }; then
  bad_usage "--control, --allow-shipped-urdf: with --no-sim only"
fi
if [ "$NO_SIM" = 1 ] && [ "$COMPOSED" = 1 ] && [ "$CONTROL" = 0 ]; then
  bad_usage "--composed --no-sim: with --control only (estimates only run observer_node)"
fi
if [ -z "$BAG" ]; then
  BAG="$ROOT/bags/run-$(date +%Y%m%d-%H%M%S)"
fi
if [ -e "$BAG" ] || [ -L "$BAG" ]; then
  bad_usage "--record $BAG: already exists; give a new bag folder"
fi

# shellcheck source=setup_env.sh
source "$ROOT/scripts/setup_env.sh"
set +e  # from here on, failures are handled one by one: everything started must be stopped
BIN="$(dirname "$VENV_PY")"

if [ "$NO_SIM" = 0 ]; then  # the simulated run: isolated unless told otherwise
  export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
  export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$((RANDOM % 102))}"
fi

# What the nodes make of their arguments (manip_observer.config.ros_args): the observer's
# urdf_path and effort_source, and the names each recorded topic is remapped to.
ROS_ARGS=(--ros-args)
for f in "${PARAMS_FILES[@]}"; do ROS_ARGS+=(--params-file "$f"); done
if ! PLAN="$("$VENV_PY" - "${ROS_ARGS[@]}" "${EXTRA[@]}" <<'EOF'
import sys
from manip_observer.config.params import is_shipped_urdf
from manip_observer.config.paths import default_urdf
from manip_observer.config.ros_args import parameter, parse_ros_args, topic
try:
    ros = parse_ros_args(sys.argv[1:])
    urdf = parameter(ros, 'observer', 'urdf_path', '') or ''
    print(f"shipped\t{int(is_shipped_urdf(str(urdf)))}")
    print(f"effort_source\t{parameter(ros, 'observer', 'effort_source', 'command')}")
    print(f"urdf\t{urdf}")
    # the simulated run: each node with no urdf_path gets the sim arm's file (model and plant
    # agree; none waits for /robot_description)
    sim = parameter(ros, 'sim_arm', 'urdf_path', '') or str(default_urdf())
    print(f"sim_urdf\t{sim}")
    for node in ('observer', 'controller', 'sim_arm'):
        if not parameter(ros, node, 'urdf_path', ''):
            print(f"unset_urdf\t{node}")
    for node, name in (('observer', 'joint_states'), ('sim_arm', 'joint_states_true'),
                       ('observer', 'joint_states_estimated'),
                       ('observer', 'effort_controller/commands'),
                       ('controller', 'desired_joint_states'), ('observer', 'diagnostics')):
        print(f"/{name}\t{topic(ros, node, name)}")
except Exception as exc:  # noqa: B902 - one line for any unreadable argument or file
    print(f'launch.sh: the ROS arguments: {exc}'.splitlines()[0], file=sys.stderr)
    sys.exit(2)
EOF
)"; then
  exit 2
fi
declare -A REMAPPED=()
URDF_SHIPPED=1
EFFORT_SOURCE=command
URDF_PATH=''
SIM_URDF=''
UNSET_URDF=()
while IFS=$'\t' read -r key value; do
  case "$key" in
    shipped) URDF_SHIPPED="$value" ;;
    effort_source) EFFORT_SOURCE="$value" ;;
    urdf) URDF_PATH="$value" ;;
    sim_urdf) SIM_URDF="$value" ;;
    unset_urdf) UNSET_URDF+=("$value") ;;
    *) REMAPPED[$key]="$value" ;;
  esac
done <<<"$PLAN"
if [ "$NO_SIM" = 1 ] && [ "$URDF_SHIPPED" = 1 ] && [ "$ALLOW_SHIPPED" = 0 ]; then
  bad_usage "--no-sim: urdf_path is the shipped PUMA-560 URDF, not your arm's; write a" \
            "parameter file for your arm with configure_arm --urdf FILE -o FILE (or" \
            "--allow-shipped-urdf for a simulated PUMA)"
fi
if [ "$NO_SIM" = 1 ]; then
  # a real arm publishes no ground truth; estimates only: no controller, no command
  TOPICS=(/joint_states /joint_states_estimated /diagnostics)
  if [ "$CONTROL" = 1 ] || [ "$EFFORT_SOURCE" = command ]; then
    TOPICS+=(/effort_controller/commands)
  fi
  if [ "$CONTROL" = 1 ]; then TOPICS+=(/desired_joint_states); fi
fi
# Every process of this run inherits the mark, so a caller can check none is left behind.
export MANIP_OBSERVER_LAUNCH_ID="${MANIP_OBSERVER_LAUNCH_ID:-$$-$(date +%s%N)}"
# Every node started here gets SIGTERM when this shell dies, even by SIGKILL (PR_SET_PDEATHSIG).
export MANIP_OBSERVER_PARENT_PID=$$

if [ -z "$DURATION" ]; then
  if ! DURATION="$("$VENV_PY" - "$SETTLE" "${PARAMS_FILES[@]}" <<'EOF'
import sys
import yaml
p = {}
for path in sys.argv[2:]:   # in order: a later file's value wins
    with open(path) as f:
        doc = yaml.safe_load(f) or {}
    for section in ('/**', '**', 'controller', '/controller'):
        p.update((doc.get(section) or {}).get('ros__parameters') or {})
print(float(p.get('move_start', 1.0)) + float(p.get('move_duration', 3.0)) + float(sys.argv[1]))
EOF
)"; then
    bad_usage "--params $PARAMS: cannot read move_start and move_duration"
  fi
fi
duration_us="$(awk -v d="$DURATION" 'BEGIN { printf "%d", d * 1000000 }')"
[ "$duration_us" -gt 0 ] || bad_usage "--duration $DURATION: must be positive"

LOG_DIR="$(mktemp -d "${TMPDIR:-/tmp}/manip_observer-launch.XXXXXX")"
NAMES=()
PIDS=()
STATUS=()   # exit code of each process once reaped, '' while running
FAILED=0
STOP_REQUESTED=0
CLEANED=0

now_us() {
  local t="${EPOCHREALTIME/./}"
  echo "${t#0}"
}

# start NAME CMD...: in a session of its own (process group = PID), output to LOG_DIR/NAME.log.
# A background job of a non-interactive shell is no group leader, so setsid does not fork and
# $! is the PID of the program itself (env and the wheels' bootstrapper exec in place). Such a
# job also starts with SIGINT and SIGQUIT ignored; env restores them, so SIGINT stops it.
start() {
  local name="$1"
  shift
  setsid env --default-signal=INT,QUIT "$@" >"$LOG_DIR/$name.log" 2>&1 </dev/null &
  NAMES+=("$name")
  PIDS+=("$!")
  STATUS+=('')
}

alive() {
  kill -0 "${PIDS[$1]}" 2>/dev/null && [ -z "${STATUS[$1]}" ]
}

reap() {  # reap I: record the exit code of a process that has ended
  local rc=0
  wait "${PIDS[$1]}" 2>/dev/null || rc=$?
  STATUS[$1]="$rc"
}

# signal_group I SIG: to the process group, and to the process itself if the group is gone.
signal_group() {
  kill -s "$2" -- "-${PIDS[$1]}" 2>/dev/null || kill -s "$2" "${PIDS[$1]}" 2>/dev/null || true
}

group_alive() {
  kill -0 -- "-${PIDS[$1]}" 2>/dev/null
}

# stop WAIT I...: SIGINT, wait up to WAIT s, then SIGTERM, then SIGKILL (whole groups).
stop() {
  local wait_s="$1" i t0 sig
  shift
  for i in "$@"; do
    if [ -z "${STATUS[$i]}" ]; then signal_group "$i" INT; fi
  done
  for sig in TERM KILL; do
    t0="$(now_us)"
    while :; do
      local running=0
      for i in "$@"; do
        if [ -z "${STATUS[$i]}" ] && ! kill -0 "${PIDS[$i]}" 2>/dev/null; then reap "$i"; fi
        if [ -z "${STATUS[$i]}" ] || group_alive "$i"; then running=1; fi
      done
      [ "$running" = 1 ] || return 0
      [ $(( $(now_us) - t0 )) -lt $(( wait_s * 1000000 )) ] || break
      sleep 0.05
    done
    for i in "$@"; do
      if [ -z "${STATUS[$i]}" ] || group_alive "$i"; then
        echo "$PROG: ${NAMES[$i]} did not stop within ${wait_s} s; sending SIG$sig" >&2
        FAILED=1
        signal_group "$i" "$sig"
      fi
    done
    wait_s="$KILL_WAIT"
  done
  for i in "$@"; do
    if [ -z "${STATUS[$i]}" ]; then reap "$i"; fi
  done
}

# shellcheck disable=SC2317  # cleanup and on_signal run from the traps below
cleanup() {
  [ "$CLEANED" = 0 ] || return 0
  CLEANED=1
  local all=() i
  for i in "${!PIDS[@]}"; do all+=("$i"); done
  if [ "${#all[@]}" -gt 0 ]; then stop "$NODE_STOP_WAIT" "${all[@]}"; fi
}

# shellcheck disable=SC2317
on_signal() {
  STOP_REQUESTED=1
}

trap on_signal INT TERM HUP
trap cleanup EXIT

DOMAIN="${ROS_DOMAIN_ID:-0 (unset)}"
DISCOVERY="${ROS_AUTOMATIC_DISCOVERY_RANGE:-SUBNET (unset)}"
echo "$PROG: ROS_DOMAIN_ID=$DOMAIN, discovery $DISCOVERY," \
     "${DURATION} s, params $PARAMS, bag $BAG" >&2
if [ "$NO_SIM" = 1 ] && [ "$CONTROL" = 1 ]; then
  echo "$PROG: --no-sim --control: no simulated arm is started. observer_node and" \
       "controller_node run on the real arm's ${REMAPPED[/joint_states]} and the controller" \
       "sends ${REMAPPED[/effort_controller/commands]} to it (domain $DOMAIN, discovery" \
       "$DISCOVERY): the arm's driver must publish and subscribe there; the controller" \
       "starts on the first estimate." >&2
elif [ "$NO_SIM" = 1 ]; then
  echo "$PROG: --no-sim: no simulated arm is started and no command is sent: observer_node" \
       "estimates on the real arm's ${REMAPPED[/joint_states]} (domain $DOMAIN, discovery" \
       "$DISCOVERY), URDF ${URDF_PATH:-shipped}." >&2
fi
if [ "$NO_SIM" = 0 ]; then
  # the sim arm's URDF, explicit, to each node without one (node-qualified: the file's node
  # sections are outranked)
  for node in "${UNSET_URDF[@]}"; do ROS_ARGS+=(-p "$node:urdf_path:=$SIM_URDF"); done
fi
CONTROLLER_ARGS=()
SIM_ARGS=()
LOCKSTEP_OBSERVER=()
if [ "$LOCKSTEP" = 1 ]; then
  # the arm owns the clock; every node runs on it, the controller ticks on it
  ROS_ARGS+=(-p use_sim_time:=true)
  CONTROLLER_ARGS=(-p controller:lockstep:=true)
  LOCKSTEP_OBSERVER=(-p observer:lockstep:=true)
  SIM_ARGS=(-p sim_arm:lockstep:=true
            -p "sim_arm:lockstep_duration:=$(awk -v d="$DURATION" 'BEGIN { printf "%.6f", d }')")
fi
OBSERVER_ARGS=("${ROS_ARGS[@]}" "${LOCKSTEP_OBSERVER[@]}")
# Node-qualified: a plain -p is a /** override, which the file's observer: section outranks.
if [ -n "$ESTIMATOR" ]; then OBSERVER_ARGS+=(-p "observer:estimator:=$ESTIMATOR"); fi
OBSERVER_ARGS+=("${EXTRA[@]}")

# The recorder first, subscribed to every topic by type before any publisher exists, with the
# observer and the controller (they publish nothing before the arm's first sample); the arm
# only once the recorder is ready, so that the bag holds the run from its first sample.
TYPED=()
for name in "${TOPICS[@]}"; do
  t="${REMAPPED[$name]}"
  case "$name" in
    /effort_controller/commands) TYPED+=("$t:std_msgs/msg/Float64MultiArray") ;;
    /diagnostics) TYPED+=("$t:diagnostic_msgs/msg/DiagnosticArray") ;;
    *) TYPED+=("$t:sensor_msgs/msg/JointState") ;;
  esac
done
start record_bag "$BIN/record_bag" -o "$BAG" --ready-file "$LOG_DIR/record_bag.ready" \
  "${TYPED[@]}" "${ROS_ARGS[@]}"
if [ "$COMPOSED" = 0 ]; then
  start observer_node "$BIN/observer_node" "${OBSERVER_ARGS[@]}"
  if [ "$NO_SIM" = 0 ] || [ "$CONTROL" = 1 ]; then
    start controller_node "$BIN/controller_node" "${ROS_ARGS[@]}" "${CONTROLLER_ARGS[@]}" \
      "${EXTRA[@]}"
  fi
fi
ready_by=$(( $(now_us) + READY_WAIT * 1000000 ))
while [ ! -f "$LOG_DIR/record_bag.ready" ] && alive 0 && [ "$(now_us)" -lt "$ready_by" ]; do
  sleep 0.05
done
if [ ! -f "$LOG_DIR/record_bag.ready" ]; then
  echo "$PROG: record_bag not ready within $READY_WAIT s; its log:" >&2
  tail -n 20 "$LOG_DIR/record_bag.log" >&2
  exit 1
fi
if [ "$COMPOSED" = 1 ]; then
  # the arm is built with the others: all of them only once the recorder is ready
  # the nodes' single-threaded LeanExecutor: the multi-threaded one stalled the sim arm's timer
  # by up to 0.85 s and failed the run even on a quiet machine (docs/performance.md)
  COMPOSED_ARGS=(--executor lean)
  if [ -n "$HANDOFF" ]; then COMPOSED_ARGS+=(--handoff "$HANDOFF"); fi
  if [ "$NO_SIM" = 1 ]; then COMPOSED_ARGS+=(--no-sim); fi
  if [ "$ALLOW_SHIPPED" = 1 ]; then COMPOSED_ARGS+=(--allow-shipped-urdf); fi
  SIM_WAIT=()
  if [ "$NO_SIM" = 0 ]; then SIM_WAIT=(-p sim_arm:wait_for_subscribers:=3); fi
  start run_composed "$BIN/run_composed" "${COMPOSED_ARGS[@]}" "${OBSERVER_ARGS[@]}" \
    "${SIM_WAIT[@]}"
  NODE_LOGS=("$LOG_DIR/run_composed.log")
  OBSERVER_LOG="$LOG_DIR/run_composed.log"
else
  if [ "$NO_SIM" = 0 ]; then
    # the arm starts once observer, controller and recorder subscribe to joint_states, so the
    # bag and the observer hold every sample from the first
    start sim_arm_node "$BIN/sim_arm_node" "${ROS_ARGS[@]}" -p sim_arm:wait_for_subscribers:=3 \
      "${SIM_ARGS[@]}" "${EXTRA[@]}"
  fi
  # the nodes started (not the logs found: a log appears only once its process has run)
  NODE_LOGS=()
  for name in "${NAMES[@]}"; do
    if [ "$name" != record_bag ]; then NODE_LOGS+=("$LOG_DIR/$name.log"); fi
  done
  OBSERVER_LOG="$LOG_DIR/observer_node.log"
fi
REC=0

deadline=$(( $(now_us) + duration_us ))
if [ "$LOCKSTEP" = 1 ]; then
  # the run is over when the arm has stopped its clock at --duration of simulated time
  deadline=$(( $(now_us) + duration_us * LOCKSTEP_SLOWDOWN + READY_WAIT * 1000000 ))
fi
while [ "$STOP_REQUESTED" = 0 ] && [ "$(now_us)" -lt "$deadline" ]; do
  if [ "$LOCKSTEP" = 1 ] && grep -q 'lockstep: done' "$LOG_DIR/sim_arm_node.log" 2>/dev/null; then
    break
  fi
  for i in "${!PIDS[@]}"; do
    if ! alive "$i"; then
      reap "$i"
      echo "$PROG: ${NAMES[$i]} died early (exit ${STATUS[$i]}); its log:" >&2
      tail -n 20 "$LOG_DIR/${NAMES[$i]}.log" >&2
      FAILED=1
    fi
  done
  [ "$FAILED" = 0 ] || break
  sleep 0.1
done
if [ "$STOP_REQUESTED" = 1 ]; then echo "$PROG: interrupted; stopping" >&2; fi
if [ "$LOCKSTEP" = 1 ] && [ "$FAILED" = 0 ] && [ "$STOP_REQUESTED" = 0 ] \
    && ! grep -q 'lockstep: done' "$LOG_DIR/sim_arm_node.log" 2>/dev/null; then
  echo "$PROG: --lockstep: the arm did not reach $DURATION s of simulated time within" \
       "$LOCKSTEP_SLOWDOWN x that of wall time; its log:" >&2
  tail -n 20 "$LOG_DIR/sim_arm_node.log" >&2
  FAILED=1
fi

# The recorder first, so that the bag ends while the loop is still closed, then the nodes.
trap '' INT TERM HUP  # a second Ctrl-C must not cut the orderly stop short
stop "$BAG_STOP_WAIT" "$REC"
NODES=()
for i in "${!PIDS[@]}"; do [ "$i" = "$REC" ] || NODES+=("$i"); done
stop "$NODE_STOP_WAIT" "${NODES[@]}"
CLEANED=1
for i in "${!PIDS[@]}"; do
  if [ "${STATUS[$i]}" != 0 ] && [ "$FAILED" = 0 ]; then
    echo "$PROG: ${NAMES[$i]} exited ${STATUS[$i]} on SIGINT; its log:" >&2
    tail -n 20 "$LOG_DIR/${NAMES[$i]}.log" >&2
    FAILED=1
  fi
done
grep -v '^\[' "$LOG_DIR/record_bag.log" >&2 || true

if [ ! -f "$BAG/metadata.yaml" ]; then
  echo "$PROG: no bag at $BAG (record_bag exited ${STATUS[$REC]}); logs in $LOG_DIR" >&2
  exit 1
fi
if [ "$NO_SIM" = 1 ] && ! grep -q -E '\[observer\].*: published [1-9]' "$OBSERVER_LOG"; then
  echo "$PROG: --no-sim: the observer estimated nothing: no ${REMAPPED[/joint_states]} of the" \
       "arm's joints arrived in domain $DOMAIN (is the arm's driver running there, with the" \
       "URDF's joint names?)" >&2
  FAILED=1
fi
echo "$PROG: final counters:" >&2
grep -h -E '\]: (published|sent) ' "${NODE_LOGS[@]}" | sed 's/^/  /' >&2 || true
SUMMARY_ARGS=("$BAG" --urdf "$URDF_PATH")
for f in "${PARAMS_FILES[@]}"; do SUMMARY_ARGS+=(--params "$f"); done
if [ -n "$MAX_ERROR" ]; then SUMMARY_ARGS+=(--max-error "$MAX_ERROR"); fi
if [ "$NO_SIM" = 1 ] && [ "$CONTROL" = 0 ]; then SUMMARY_ARGS+=(--estimates-only); fi
for name in "${TOPICS[@]}"; do SUMMARY_ARGS+=(--remap "$name:=${REMAPPED[$name]}"); done
if ! "$VENV_PY" -m manip_observer.cli.launch_summary "${SUMMARY_ARGS[@]}"; then
  FAILED=1
fi
if [ "$FAILED" != 0 ]; then
  echo "$PROG: the run failed; logs in $LOG_DIR" >&2
  exit 1
fi
rm -rf "$LOG_DIR"
exit 0
