# Ablation row "+FT" of the paper's ablation table: the feature-map transformer without the modulation layer.
# The training is the paper preset's (hift_alexnet_paper: data, schedule, loss, published quirks);
# only the lines below differ.   hift train --config hift_ablation_ft --set ... --out runs/ablation_ft
extends: hift_alexnet_paper
model:
  variant: ft
out_dir: runs/ablation_ft
