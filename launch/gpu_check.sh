#!/usr/bin/env bash
# Every GPU figure of agra_jax in one call, under a hard overall deadline (default 480 s, install included):
#   bash launch/gpu_check.sh [--smoke] [--out DIR] [--deadline-s S]
# 1. installs what the image lacks of ml-collections / absl-py / PyYAML from carried wheels (no network:
#    pip --no-index --find-links, into a private --target directory put on PYTHONPATH). Wheels are looked for in
#    $AGRA_WHEELS, shared/wheels, wheels/ (git-ignored). Fetch them on a machine with network (README, Benchmarks):
#      pip download --python-version 3.12 --platform manylinux2014_x86_64 --only-binary=:all: -d wheels \
#          ml-collections absl-py
# 2. runs `python -m agra_jax.bench check` (one process: device and versions, cuDNN vs XLA attention, the
#    real-config train step at the largest per-device batch that fits, inference latency at batch 1 and 8) and
#    writes DIR/gpu_check.json and DIR/gpu_check.md after every section; DIR defaults to $OUT, else ./gpu_check_out.
# --smoke: the same code on the real config shrunk to CPU size, on the host CPU (the CI test of this script).
# Exit status: 0 every figure measured; 1 a step failed (message on stderr, the JSON keeps what was measured);
# 2 finished with sections skipped at the deadline or a recorded cuDNN error; 124 killed at the hard deadline.
set -uo pipefail

START=$(date +%s)
SMOKE=""
DEADLINE=480
OUT_DIR="${OUT:-}"
usage() { sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'; }
while [ $# -gt 0 ]; do
  case "$1" in
    --smoke) SMOKE="--smoke" ;;
    --out) OUT_DIR="${2:?--out needs a directory}"; shift ;;
    --out=*) OUT_DIR="${1#--out=}" ;;
    --deadline-s) DEADLINE="${2:?--deadline-s needs seconds}"; shift ;;
    --deadline-s=*) DEADLINE="${1#--deadline-s=}" ;;
    -h|--help) usage; exit 0 ;;
    *) echo "gpu_check.sh: unknown argument '$1' (see --help)" >&2; exit 64 ;;
  esac
  shift
done

log() { echo "[$(date +%H:%M:%S) +$(( $(date +%s) - START ))s] $*"; }
fail() { echo "gpu_check.sh: FAILED: $*" >&2; exit 1; }

cd "$(dirname "$0")/.." || fail "cannot cd to the repository root"
OUT_DIR="${OUT_DIR:-$PWD/gpu_check_out}"
mkdir -p "$OUT_DIR" || fail "cannot create $OUT_DIR"
OUT_DIR="$(cd "$OUT_DIR" && pwd)"
PY="${PYTHON:-python3}"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
log "gpu_check: $($PY --version 2>&1), out $OUT_DIR, deadline ${DEADLINE} s ${SMOKE}"

# ---- 1. packages the image may lack, from carried wheels
missing=$("$PY" - <<'EOF'
import importlib.util, sys
required = ("jax", "flax", "optax", "orbax", "chex", "einops", "numpy", "safetensors")
absent = [m for m in required if importlib.util.find_spec(m) is None]
if absent:
    sys.exit(f"gpu_check.sh: FAILED: the image lacks {', '.join(absent)} (not carried as wheels)")
wanted = (("ml_collections", "ml-collections"), ("absl", "absl-py"), ("yaml", "PyYAML"))
print(" ".join(pkg for module, pkg in wanted if importlib.util.find_spec(module) is None))
EOF
) || exit 1
if [ -n "$missing" ]; then
  WHEELS=""
  for d in "${AGRA_WHEELS:-}" shared/wheels wheels; do
    if [ -n "$d" ] && [ -d "$d" ]; then WHEELS="$d"; break; fi
  done
  [ -n "$WHEELS" ] || fail "missing $missing and no wheel directory (\$AGRA_WHEELS, shared/wheels or wheels/; see README)"
  SITE="${TMPDIR:-/tmp}/agra_gpu_check_site"
  log "installing $missing from $WHEELS into $SITE"
  # shellcheck disable=SC2086  # $missing is a list of package names
  "$PY" -m pip install --quiet --no-index --find-links "$WHEELS" --target "$SITE" --no-deps $missing \
    || fail "pip could not install $missing from $WHEELS (wheels for $($PY -c 'import sys; print(sys.version.split()[0])')?)"
  export PYTHONPATH="$PYTHONPATH:$SITE"
fi

# ---- 2. the measurements, in one process
if [ -z "$SMOKE" ]; then
  export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.90}"  # room for the largest batch; cuDNN and cuBLAS handles live outside
fi
SOFT=$(( START + DEADLINE - 15 ))  # sections stop here; 15 s remain for the final writes and the kill margin
LEFT=$(( SOFT - $(date +%s) ))
[ "$LEFT" -gt 30 ] || fail "only ${LEFT} s left of the ${DEADLINE} s deadline after the install"
log "running python -m agra_jax.bench check (${LEFT} s)"
timeout -k 5 $(( LEFT + 10 )) "$PY" -m agra_jax.bench check --out "$OUT_DIR" --deadline-at "$SOFT" $SMOKE
rc=$?
if [ "$rc" -eq 124 ] || [ "$rc" -eq 137 ]; then
  "$PY" - "$OUT_DIR/gpu_check.json" <<'EOF' || true
import json, sys
path = sys.argv[1]
report = json.load(open(path))
report["status"] = "killed at the hard deadline"
json.dump(report, open(path, "w"), indent=2)
EOF
  echo "gpu_check.sh: FAILED: killed at the hard deadline (${DEADLINE} s); measured so far: $OUT_DIR/gpu_check.json" >&2
  exit 124
fi
log "done (exit $rc): $OUT_DIR/gpu_check.json, $OUT_DIR/gpu_check.md"
exit "$rc"
