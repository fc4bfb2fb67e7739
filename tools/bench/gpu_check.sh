#!/bin/bash
# The GPU check (issue 24), <= 5 minutes on one H100 after the install: CUDA is there, the
# contract smoke tests pass on it (the scripts' --device auto picks CUDA), and every script's
# updates/s at its defaults and i-RMIRL's under --compile. Run from the repository root:
#     bash tools/bench/gpu_check.sh            # writes $OUT/gpu_bench.json when OUT is set
set -euo pipefail
python -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.cuda.get_device_name())"
export OFFLINE_IRL_DATA="$(mktemp -d)" HYPOTHESIS_PROFILE=ci
timeout 150 python -m pytest -q -p no:cacheprovider -x tests/test_scripts.py -k "smoke or resume or same_seed"
timeout 240 python tools/bench/gpu_bench.py --steps 500 ${OUT:+--out "$OUT/gpu_bench.json"}
