# Ablation row "+OT" of the paper's ablation table: a standard transformer with learned object queries over the summed levels.
# The training is the paper preset's (hift_alexnet_paper: data, schedule, loss, published quirks);
# only the lines below differ.   hift train --config hift_ablation_ot --set ... --out runs/ablation_ot
extends: hift_alexnet_paper
model:
  variant: ot
out_dir: runs/ablation_ot
