# Ablation row "+HFT (RL)" of the paper's ablation table: HiFT's network trained with the rectangle cls2 label instead of the circular one.
# The training is the paper preset's (hift_alexnet_paper: data, schedule, loss, published quirks);
# only the lines below differ.   hift train --config hift_ablation_hft_rl --set ... --out runs/ablation_hft_rl
extends: hift_alexnet_paper
model:
  variant: hft_rl
data:
  cls2_label: rectangle
out_dir: runs/ablation_hft_rl
