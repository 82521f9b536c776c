#!/bin/bash
# Probe (issue 35 item 2; lives only in the commit that ran it): ms per default-run training step for each thread candidate, alone and beside one busy
# pure-Python loop, one sitting. Each row: python train.py for 25 steps (40 demos), median of steps 6-25.
cd /work/main
run() {  # name, command...
  local name=$1; shift
  "$@" --episodes 40 --steps 25 --log-every 0 --eval-episodes 0 --ckpt-every 1000 --out /tmp/thr_run > /tmp/thr_$name.log 2>&1
  python - "$name" <<'PY'
import re, sys, statistics
name = sys.argv[1]
text = open(f"/tmp/thr_{name}.log").read()
ms = [float(m) for m in re.findall(r"\| (\d+) ms/step", text)][5:25]
thr = re.search(r"(\d+) threads", text)
print(f"| {name} | {thr.group(1) if thr else '-'} | {statistics.median(ms):.0f} | {len(ms)} |", flush=True)
PY
}
for load in alone busy; do
  if [ $load = busy ]; then python -c "while True: pass" & BUSY=$!; sleep 2; fi
  echo "### $load"
  run ${load}_2threads env OMP_NUM_THREADS=2 python train.py
  run ${load}_1thread env OMP_NUM_THREADS=1 python train.py
  run ${load}_2passive env OMP_NUM_THREADS=2 OMP_WAIT_POLICY=PASSIVE python train.py
  run ${load}_free_cores python train.py
  run ${load}_ddp_2x1 env OMP_NUM_THREADS=1 torchrun --standalone --nproc_per_node=2 train.py
  if [ $load = busy ]; then kill $BUSY; fi
done
