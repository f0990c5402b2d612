# session 7: rotated-walker2d two-sequence maps (plain least squares, ridge 1) deployed on 50 episodes of seeds 2-4.
set -u
t0=$(date +%s)
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .gpu/ant/*.whl > /tmp/install.log 2>&1 || { tail -5 /tmp/install.log; exit 3; }
source .gpu/bin/env.sh
python3 -c "import mujoco, gymnasium, iceoryx2; print('ok', mujoco.__version__)" || exit 4
lscpu | grep "Model name" | tee $OUT/box.txt; echo "install $(( $(date +%s) - t0 )) s"
W=/tmp/w; mkdir -p $W; c=0
for seed in 2 3 4; do
  for pair in plain:models/maps/matched-budget/rotated-walker2d-2seq.json ridge1:runs/w2seq/rot_ridge1.json; do
    tag=${pair%%:*}; map=${pair#*:}
    taskset -c $c,$((c+1)) timeout 480 lumos deploy --task rotated-walker2d --undo $map --episodes 50 --worlds 10 --seed $seed --wait polite --json > $W/rw2_50ep_${tag}_seed$seed.deploy.json 2> $W/rw2_${tag}_$seed.err &
    c=$((c+2))
  done
done
wait
cd $W && tar czf $OUT/walker.tgz *.json *.err; ls -la $OUT; echo "total $(( $(date +%s) - t0 )) s"
