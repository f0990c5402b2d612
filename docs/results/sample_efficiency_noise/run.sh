#!/bin/bash
# session 10: rotated-halfcheetah LUMOS-LIN budget sweep with --weights noise (issue 7)
cd /work/main
export PATH=$PWD/.venv/bin:$PATH LUMOS_BIN=$PWD/runs/s10/lumos_se2
python sim_bridge/scripts/sample_efficiency.py run --task rotated-halfcheetah --weights noise \
  --rollouts 100 250 500 --seeds 0 1 2 --out docs/results/sample_efficiency_noise --maps runs/s10/se_maps_noise
# session 11: the small budgets of rotated-halfcheetah, and the fusion-halfcheetah sweep
python sim_bridge/scripts/sample_efficiency.py run --task rotated-halfcheetah --weights noise \
  --rollouts 10 25 50 --seeds 0 1 2 --out docs/results/sample_efficiency_noise --maps runs/s11/se_maps_noise
python sim_bridge/scripts/sample_efficiency.py run --task fusion-halfcheetah --weights noise \
  --rollouts 10 25 50 100 250 --seeds 0 1 2 --out docs/results/sample_efficiency_noise --maps runs/s11/se_maps_noise
