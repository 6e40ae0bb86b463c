# Ablation row "HiFT" of the paper's ablation table: the full model (the same network and training as hift_alexnet_paper).
# The training is the paper preset's (hift_alexnet_paper: data, schedule, loss, published quirks);
# only the lines below differ.   hift train --config hift_ablation_hift --set ... --out runs/ablation_hift
extends: hift_alexnet_paper
model:
  variant: hift
out_dir: runs/ablation_hift
