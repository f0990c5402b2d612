#!/bin/bash
# Device run for PixelCartPole (issue 5's pixel part), on one GPU machine with EGL rendering:
#   bound  the supervised diagnostic sim_bridge/scripts/pixel_upper_bound.py at larger maps and
#          datasets than the 2-core VM allows, and with DAgger rounds (arms run side by side);
#   lumos  LUMOS itself (lumos calibrate --method mlp) at the paper's pixel budget (500
#          source-anchored sequences x 500 target rollouts x 5 steps = 1.25M target samples,
#          20 source rollouts), training on CUDA with the whole buffer, then lumos deploy.
# Frames come from NVIDIA's EGL rasteriser (MUJOCO_GL=egl), not the task's default OSMesa
# llvmpipe: the same scene and 4x MSAA, but not the same edge pixels, so everything here is
# measured, fitted and deployed on EGL frames alone.
# Payload (ignored folders, carried): .gl/*.deb (the GL loaders: apt-get download libvulkan1 libegl1 libglvnd0
# libopengl0 libgl1 libglx0 libgles2), .gpu/w/*.whl as in polar_ant_gpu.sh's header plus pyopengl==4.0.0
# (mujoco.egl imports it), and .gpu/bin/lumos.xz (xz -9e of the stripped release binary). The tree the device
# takes is capped at about 64,000,000 bytes (the tracked files are 47.4 MB), so the pyopengl wheel is
# repacked without OpenGL/GL, GLU, GLES1-3, GLSC2, GLX, WGL, GLUT, Tk and their raw/ twins (3.1 MB -> 0.74 MB;
# EGL frames identical with and without them, checked on this VM's Mesa EGL).
# Session 25 timings (H100, 8 sims, EGL): 500 x 100 rollouts (250k target samples) sampled in 62 s and trained
# 10,000 full-batch epochs in 105 s. The paper's 500 x 500 needs about 5 min of sampling and 9 min of training
# (12 GB buffer): two calls, the second within the 30 s idle release, resuming from the checkpoint.
# usage (repo root): bash runtime/mlp/scripts/pixel_gpu.sh STEP...
#   STEP: bound | lumos[:SEED[:EXTRA-FLAGS]] | retrain:SEED:FLAGS (a new network on lumos:SEED's checkpointed data)
# Results go under /tmp/px and are returned as $OUT/pixel_gpu.tgz; a second call on the warm machine
# resumes an unfinished calibration from its checkpoint (CAL_S bounds each call's calibration).
set -u
for f in .gl/*.deb; do dpkg -x $f /; done; ldconfig
export __EGL_VENDOR_LIBRARY_FILENAMES=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
export MUJOCO_GL=egl PYTHONUNBUFFERED=1
. "$(dirname "$0")/gpu_env.sh"
W=/tmp/px; mkdir -p $W
(nvidia-smi --query-gpu=name,memory.total --format=csv,noheader; nproc; python3 --version; date -u) > $W/machine.txt 2>&1
B=sim_bridge/scripts/pixel_upper_bound.py
pids=()
for step in "$@"; do
  case $step in
  bound)
    # Session 25 ran 9 fits of 27 in a 520 s call with all arms in one process (about 50 s a fit and its
    # evaluation, on a shared GPU, Python-bound), so each map size now has its own process.
    for h in "16" "256" "256,256"; do
      timeout ${BOUND_S:-520} python3 $B --worlds 1024 --steps 200 --hidden "$h" --sizes 51200,204800 --epochs 100 \
        --device cuda --out $W/bound_sizes_h${h/,/x}.json > $W/bound_sizes_h${h/,/x}.log 2>&1 &
      pids+=($!)
    done
    # DAgger: the map's own closed loop adds its states (with the source policy's noise 0.5, and 0.2).
    for n in 0.5 0.2; do
      timeout ${BOUND_S:-520} python3 $B --worlds 256 --steps 200 --hidden "256,256" --epochs 100 --noise $n --dagger 2 \
        --seeds 0,1 --device cuda --out $W/bound_dagger_n$n.json > $W/bound_dagger_n$n.log 2>&1 &
      pids+=($!)
    done ;;
  lumos*|retrain*)
    IFS=: read -r kind S X <<< "$step"; S=${S:-0}; tag=pixel_gpu_r${ROLL:-500}_s$S${X:+_$(echo "$X" | tr -cd 'a-z0-9' | head -c 24)}
    m=$W/$tag.map.json.gz; base=$W/pixel_gpu_r${ROLL:-500}_s$S.ck
    # The checkpoint's name leaves out --epochs/--final-epochs, the flags a resume may change.
    ck=$W/pixel_gpu_r${ROLL:-500}_s$S$(echo "$X" | sed -E 's/--(final-)?epochs +[0-9]+//g' | tr -cd 'a-z0-9' | head -c 24 | sed 's/^./_&/').ck
    if [ ! -s $m ] && [ $kind = lumos ]; then
      # The sampled data are checkpointed right after sampling (the whole 12 GB buffer), for resume
      # and for retrain arms, then every CK_EVERY epochs (default 2500, about 2 min at the paper's
      # budget), so a call stopped in training resumes near where it was; not every 30 s, which
      # would rewrite the growing buffer while it is sampled.
      LD_PRELOAD=$TL/libtorch_cuda.so timeout ${CAL_S:-480} /tmp/bin/lumos calibrate --task pixelcartpole --method mlp --seed $S \
        --sequences 500 --rollouts ${ROLL:-500} --source-rollouts 20 --sims ${SIMS:-8} --device cuda --buffer-mb 14000 $X \
        --checkpoint-secs 86400 --checkpoint-every ${CK_EVERY:-2500} --checkpoint $ck $([ -f $ck ] && echo --resume $ck) --json --out $m \
        > $W/$tag.report.json 2>> $W/$tag.err
      echo "$tag calibrate rc $? $(date +%T)"; tail -c 400 $W/$tag.err
    elif [ ! -s $m ] && [ -f $base ]; then
      # A new network under this arm's flags on seed S's sampled data: no target sample is drawn again.
      LD_PRELOAD=$TL/libtorch_cuda.so timeout ${RETRAIN_S:-240} /tmp/bin/lumos calibrate --task pixelcartpole --method mlp --seed $S \
        --sequences 500 --rollouts ${ROLL:-500} --source-rollouts 20 --sims ${SIMS:-8} --device cuda --buffer-mb 14000 $X \
        --resume $base --retrain --json --out $m > $W/$tag.report.json 2>> $W/$tag.err
      echo "$tag retrain rc $? $(date +%T)"; tail -c 400 $W/$tag.err
    fi
    if [ -s $m ]; then
      for ds in ${DEPLOY_SEEDS-0 1 2}; do
        f=$W/$tag.deploy_ds$ds.json
        [ -s $f ] || timeout 120 /tmp/bin/lumos deploy --task pixelcartpole --undo $m --episodes 10 --worlds 10 --seed $ds \
          --wait polite --json > $f 2> $f.err
        python3 -c "import json;d=json.load(open('$f'));print('$tag ds',$ds,round(d['ratio_lifted_over_source'],3),{r['row']:round(r['return_mean']) for r in d['rows']})"
      done
    fi ;;
  esac
done
[ ${#pids[@]} -gt 0 ] && wait "${pids[@]}"
for f in $W/bound_*.log; do [ -f $f ] && { echo "== $f"; cat $f; }; done
cd $W && tar czf $OUT/pixel_gpu.tgz --exclude='*.ck' --exclude='*.ck.*' --exclude='*.map.json.gz' *.json *.log *.err *.txt 2>/dev/null
cp $W/*.map.json.gz $OUT/ 2>/dev/null; ls -la $OUT
