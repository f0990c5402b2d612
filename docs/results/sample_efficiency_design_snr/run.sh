#!/bin/bash
# session 11: rotated-halfcheetah LUMOS-LIN budget sweep with designed sequences (snr) and --weights noise (issues 7, 9)
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH
python sim_bridge/scripts/sample_efficiency.py run --task rotated-halfcheetah --weights noise \
  --actions design --design-criterion snr --design-budget 2048 \
  --rollouts 10 25 50 100 --seeds 0 1 2 --out docs/results/sample_efficiency_design_snr --maps runs/se_maps_design
python sim_bridge/scripts/sample_efficiency.py summarize --lumos docs/results/sample_efficiency_design_snr \
  --scratch docs/results/sample_efficiency/scratch --out docs/results/sample_efficiency_design_snr/summary.json
