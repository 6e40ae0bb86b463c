# A tiny training run that works offline on a laptop CPU in about a minute: procedural synthetic
# sequences (hift.data.synthetic), a few steps, a 2-sequence synthetic validation.
#   hift train --config cpu_smoke --out runs/smoke
# It only checks that the pipeline runs end to end (loss, checkpoints, resume, validation); it
# does not train a useful tracker.
model:
  backbone: alexnet
  # "fixed": the released code's reshape in the modulation layer mixes the samples of a batch
  # (see hift.models.config.ModelConfig); new training runs keep samples independent.
  modulation_layout: fixed
data:
  samples_per_epoch: 8
  negative: 0.05
  seed: 0
  sources:
    - {kind: synthetic, name: synthetic, seed: 0, num_sequences: 8, num_frames: 40, frame_range: 20}
epochs: 2
batch_size: 4            # GLOBAL batch (all processes together)
accumulation_steps: 1
num_workers: 0
amp: false
device: cpu
seed: 0
schedule:
  warmup_epochs: 1
  backbone_train_epoch: 1    # layers 3-5 start training in the second (last) epoch
  # 0.1 x the learning rate for the last regression convolution: at the full published rate one
  # step pushes its codes past the +-0.99 clip, where the IoU term has no gradient (TrainConfig docs).
  box_output_lr_multiplier: 0.1
optimizer:
  grad_clip: 10.0
checkpoint:
  every_steps: 1
  keep_epochs: true
validation:
  enabled: true
  sequences: 2
  frames: 12
  frame_height: 160
  frame_width: 200
log:
  every_steps: 1
  tensorboard: false
out_dir: runs/cpu_smoke
