# Ablation row "+HFT (PE)" of the paper's ablation table: the hierarchical feature transformer with the position encoding also on the low-resolution map.
# The training is the paper preset's (hift_alexnet_paper: data, schedule, loss, published quirks);
# only the lines below differ.   hift train --config hift_ablation_hft_pe --set ... --out runs/ablation_hft_pe
extends: hift_alexnet_paper
model:
  variant: hft_pe
out_dir: runs/ablation_hft_pe
