#!/bin/bash
# session 10: rotated-halfcheetah LUMOS-LIN budget sweep with --ridge twin (issue 7)
cd /work/main
export PATH=$PWD/.venv/bin:$PATH LUMOS_BIN=$PWD/runs/s10/lumos_se
python sim_bridge/scripts/sample_efficiency.py run --task rotated-halfcheetah --ridge twin \
  --rollouts 10 25 50 100 250 500 --seeds 0 1 2 --out docs/results/sample_efficiency_twin --maps runs/s10/se_maps
#!/bin/bash
# session 10: rotated-halfcheetah twin sweep, 180k budget (after rw2_ridge.sh)
cd /work/main
export PATH=$PWD/.venv/bin:$PATH LUMOS_BIN=$PWD/runs/s10/lumos_se
python sim_bridge/scripts/sample_efficiency.py run --task rotated-halfcheetah --ridge twin \
  --rollouts 1000 --seeds 0 1 2 --out docs/results/sample_efficiency_twin --maps runs/s10/se_maps
