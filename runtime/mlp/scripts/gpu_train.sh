#!/usr/bin/env bash
# Device run: paper-budget PolarHalfCheetah checkpoints (sampled on the 2-core CPU machine,
# 200 epochs there) continued to 10,000 epochs with tch on CUDA; then trainer throughput
# (lumos-mlp tch vs PyTorch, same shapes) on CUDA.
# Payload (carry it as one ignored folder, e.g. runs/mlp_gpu/, < 64 MiB): the stripped
# target/release/examples/bench_train, the checkpoints ck_s{0,1,2}.bin written by
#   lumos calibrate --task polar-halfcheetah --method mlp --seed S --epochs 200 --final-epochs 100 --device cpu --checkpoint ck_sS.bin
# and runtime/mlp/scripts/bench_torch.py; then run this script from the repo root there.
set -u
cd "$(dirname "$0")/../../.."  # the repo root
TL=$(python3 -c 'import torch,os;print(os.path.dirname(torch.__file__))')/lib
export LD_LIBRARY_PATH=$TL LD_PRELOAD=$TL/libtorch_cuda.so
B=runs/mlp_gpu/bench_train
chmod +x $B
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/gpu.txt
python3 -c 'import torch; print(torch.__version__)' | tee -a $OUT/gpu.txt
for s in 0 1 2; do
  timeout 45 $B --checkpoint runs/mlp_gpu/ck_s$s.bin --epochs 9800 --device cuda \
    --map $OUT/map_gpu_s$s.json --task polar-halfcheetah --source halfcheetah | tee $OUT/train_s$s.json
done
for spec in 500,10,17,17,17,128:300 500,10,105,105,105,256:30; do
  shape=${spec%%:*}; ep=${spec##*:}
  for r in 1; do
    timeout 20 $B --shape $shape --epochs $ep --device cuda | sed 's/^{/{"impl":"lumos-mlp",/' | tee -a $OUT/bench_cuda.jsonl
    timeout 25 python3 runs/mlp_gpu/bench_torch.py --shape $shape --epochs $ep --device cuda --threads 1 | tee -a $OUT/bench_cuda.jsonl
  done
done
