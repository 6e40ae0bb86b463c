# Ablation row "Baseline" of the paper's ablation table: no transformer: the three down-sampled correlation maps are summed into the heads.
# The training is the paper preset's (hift_alexnet_paper: data, schedule, loss, published quirks);
# only the lines below differ.   hift train --config hift_ablation_baseline --set ... --out runs/ablation_baseline
extends: hift_alexnet_paper
model:
  variant: baseline
out_dir: runs/ablation_baseline
