# How the default model shipped with hift (src/hift/weights/hift_default.pt) was trained: HiFT on
# the ImageNet-pretrained EfficientNet-Lite0, backbone frozen (only the adjust neck, correlation
# down-sampling, transformer and heads learn), on the real data of ../shared/data/train plus
# procedural synthetic sequences, on a 2-core CPU. See MODEL.md for the result.
#
#   hift train --config hift_default_cpu --out runs/default_cpu            # from the repository root
#   hift train --config hift_default_cpu --out runs/default_cpu --resume   # continue after a stop
#
# Held out: the first two sequences (sorted by name) of ../shared/data/train/sequences, Biker and
# S0310, are the validation set that picks the best checkpoint of a run. DTB70 is never used for
# training; its TRE runs are half of the held-out score that compared later checkpoints and chose the
# tracker's template update and online filter (MODEL.md, Training). Paths are relative to the
# repository root.
model:
  backbone: efficientnet_lite0
  backbone_pretrained: true
  modulation_layout: fixed     # the published reshape would mix the samples of a batch
  variant: hift
  feedforward_dim: 512         # slimmer transformer feed-forward: most accuracy per CPU hour
data:
  samples_per_epoch: 1200
  negative: 0.05
  gray: 0.05
  template: {shift: 4, scale: 0.05, blur: 0.0, flip: 0.0, color: 1.0}
  search: {shift: 64, scale: 0.18, blur: 0.2, flip: 0.0, color: 1.0}
  cls2_label: circular
  seed: 0
  sources:
    - {kind: image_boxes, name: photos, annotation: ../shared/data/train/images/annotations.json, num_use: 450}
    - {kind: images, name: imagenet_sample, annotation: ../shared/data/train/imagenet_sample/index.json, num_use: 150}
    - {kind: sequences, name: sequences, root: ../shared/data/train/sequences,
       split: src/hift/configs/splits/default_model_train_sequences.txt, frame_range: 30, num_use: 350}
    - {kind: synthetic, name: synthetic, seed: 0, num_sequences: 256, num_frames: 100, frame_range: 60, num_use: 250}
epochs: 8
batch_size: 16
num_workers: 2
amp: true
device: auto
seed: 0
optimizer: {momentum: 0.9, weight_decay: 0.0001, grad_clip: 10.0}
schedule:
  warmup_epochs: 2
  warmup_start_lr: 0.005
  warmup_end_lr: 0.01
  start_lr: 0.01
  end_lr: 0.0005
  backbone_train_layers: []    # pretrained features stay frozen on a CPU budget
  backbone_train_epoch: 0
  backbone_lr_multiplier: 0.1
  box_output_lr_multiplier: 0.1  # keeps the regression codes inside the +-0.99 clip (see TrainConfig docs)
loss: {loc_weight: 2.4, cls_weight: 1.0, box_loss: iou}
checkpoint: {every_steps: 50, keep_epochs: false}
validation: {enabled: true, every_epochs: 2, root: ../shared/data/train/sequences, sequences: 2, frames: 0}
log: {every_steps: 10, tensorboard: false}
out_dir: runs/hift_default_cpu
