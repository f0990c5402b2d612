# session 7: lumos calibrate --prune + deploy on more seeds/tasks, 8 jobs of 2 cores each.
set -u
t0=$(date +%s)
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .gpu/ant/*.whl > /tmp/install.log 2>&1 || { tail -5 /tmp/install.log; exit 3; }
source .gpu/bin/env.sh
python3 -c "import mujoco, gymnasium, iceoryx2; print('ok', mujoco.__version__)" || exit 4
nproc; lscpu | grep "Model name" | tee $OUT/box.txt; echo "install $(( $(date +%s) - t0 )) s"
W=/tmp/p; mkdir -p $W
job() { # cores tag episodes calibrate-args...
  local c=$1 tag=$2 ep=$3; shift 3
  local task=$(echo "$@" | sed 's/.*--task \([^ ]*\).*/\1/')
  taskset -c $c timeout 470 lumos calibrate "$@" --prune --sims 2 --threads 1 --json --out $W/$tag.map.json > $W/$tag.calibrate.json 2> $W/$tag.err || { echo "$tag calibrate failed"; return; }
  taskset -c $c timeout $(( 535 - ($(date +%s) - t0) )) lumos deploy --task $task --undo $W/$tag.map.json --episodes $ep --worlds 10 --seed 0 --wait polite --json > $W/$tag.deploy.json 2>> $W/$tag.err
  echo "$tag done $(( $(date +%s) - t0 )) s"
}
job 0,1 rant_r2000_s2 50 --task rotated-ant --horizon 106 --rollouts 2000 --source-rollouts 2000 --seed 2 &
job 2,3 rant_r2000_s3 50 --task rotated-ant --horizon 106 --rollouts 2000 --source-rollouts 2000 --seed 3 &
job 4,5 rant_r500_s0 50 --task rotated-ant --horizon 106 --rollouts 500 --source-rollouts 2000 --seed 0 &
job 6,7 rant_r500_s1 50 --task rotated-ant --horizon 106 --rollouts 500 --source-rollouts 2000 --seed 1 &
job 8,9 rant_r500_s2 50 --task rotated-ant --horizon 106 --rollouts 500 --source-rollouts 2000 --seed 2 &
job 10,11 fant_2x212_s1 50 --task fusion-ant --horizon 212 --sequences 2 --rollouts 1000 --source-rollouts 2000 --seed 1 &
job 12,13 fant_2x212_s2 50 --task fusion-ant --horizon 212 --sequences 2 --rollouts 1000 --source-rollouts 2000 --seed 2 &
job 14,15 rant_r2000_s1 50 --task rotated-ant --horizon 106 --rollouts 2000 --source-rollouts 2000 --seed 1 &
wait
cd $W && tar czf $OUT/prune.tgz *.json *.err; ls -la $OUT; echo "total $(( $(date +%s) - t0 )) s"
