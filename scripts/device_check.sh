#!/usr/bin/env bash
# The GPU checks of `--device cuda`, as one prepared command for a session that is lent a GPU machine
# (docs/training.md, "On a GPU"). From the repository root:
#
#     bash scripts/device_check.sh [OUTDIR]          # OUTDIR defaults to $OUT, else /tmp/device_check
#
# 1. tests/test_cuda.py: the batched env, the sum tree and one update on the GPU against the CPU;
#    a GPU training is deterministic and resumes exactly; its model is used by gdm-eval and gdm-export
#    on the CPU.
# 2. benchmarks/train_throughput.py on the GPU, then on this machine's CPU (same machine, same script).
# 3. The paper protocol as gdm-experiment runs it (train/configs/paper.toml, a validation check every
#    200 episodes) for PAPER_EPISODES episodes (default 400) on the GPU, and the wall time that
#    projects to its 5000.
#
# Needs torch (with CUDA), numpy, scikit-learn, matplotlib, tqdm, onnx, onnxruntime and pytest; not
# pymavlink, gymnasium or ray. Nothing is installed: the repository is put on PYTHONPATH.
# DEVICE=cpu runs the same steps on the CPU (a dry run of the script where there is no GPU).
# A step that fails is reported and the next one still runs; the exit status is the number of failures.
set -uo pipefail
cd "$(dirname "$0")/.."
OUTDIR=${1:-${OUT:-/tmp/device_check}}
DEVICE=${DEVICE:-cuda}
N=${PAPER_EPISODES:-400}
mkdir -p "$OUTDIR"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
failed=0
step() {  # step NAME CMD...: run CMD, its output to the terminal and OUTDIR/NAME.txt, and time it
    local name=$1 t0 rc
    shift
    echo "== $name: $*"
    t0=$(date +%s)
    "$@" 2>&1 | tee "$OUTDIR/$name.txt"
    rc=${PIPESTATUS[0]}
    echo "== $name: exit $rc after $(( $(date +%s) - t0 )) s"
    [ "$rc" -eq 0 ] || failed=$((failed + 1))
}

step device python -c "import torch, sys; print(sys.version.split()[0], 'torch', torch.__version__, 'cuda', \
torch.cuda.is_available(), torch.cuda.get_device_name(0) if torch.cuda.is_available() else '-'); \
import os; print('cpus', os.cpu_count())"
step test_cuda python -m pytest -q -rs -p no:cacheprovider tests/test_cuda.py
step throughput_"$DEVICE" python benchmarks/train_throughput.py --device "$DEVICE" --episodes 20 --fast-episodes 256 \
    --ref-episodes 2 --rounds 1
if [ "$DEVICE" != cpu ]; then
    step throughput_cpu python benchmarks/train_throughput.py --device cpu --threads 2 --episodes 4 --fast-episodes 128 \
        --ref-episodes 2 --rounds 1
fi
run=$(mktemp -d)
step paper_"$DEVICE" python -c "from train.train_cli import cli; cli()" --config paper --episodes "$N" --device "$DEVICE" \
    --validate-every 200 --out "$run/paper" --json --no-progress
step projection python - "$OUTDIR/paper_$DEVICE.txt" "$N" <<'EOF'
import json, sys
res = json.loads(open(sys.argv[1]).read().strip().splitlines()[-1])
n = int(sys.argv[2])
wall = float(res["wall_s"])
print(f"paper protocol, {n} episodes (validation every 200 included): {wall:.1f} s, "
      f"{res['env_steps_per_s']:.0f} env-steps/s")
print(f"projected 5000 episodes: {wall * 5000 / n / 60:.1f} min (goal: <= 20 min per model)")
EOF
rm -rf "$run"
echo "== $failed step(s) failed; outputs in $OUTDIR"
exit "$failed"
