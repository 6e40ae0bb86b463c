"""Data: dataset readers, pair sampling, augmentation, training labels, synthetic data.

Building the training data of a run (what the training loop needs)::

    from hift.config import from_dict
    from hift.data.pairs import DataConfig, GlobalBatchSampler, build_pair_dataset, make_loader

    cfg = from_dict(DataConfig, yaml_mapping["data"], where="config.data")   # strict: unknown key = error
    dataset = build_pair_dataset(cfg, base_dir=config_file.parent)          # relative paths from there
    sampler = GlobalBatchSampler(len(dataset), global_batch_size=220, rank=rank, world_size=world_size)
    loader = make_loader(dataset, sampler, num_workers=4)
    for epoch in range(start_epoch, epochs):
        sampler.set_epoch(epoch, start_batch=resume_batch if epoch == start_epoch else 0)
        for batch in loader:          # dict of tensors, keys below, batch = global / world_size
            ...
            skipped_images += int(batch["skipped"].sum())   # corrupt images skipped (log it)

A batch holds ``template`` (B,3,127,127) and ``search`` (B,3,287,287) float32 BGR 0..255 (no
normalisation), ``bbox`` (B,4) corners on the search crop, and the targets of
:mod:`hift.data.labels`: ``cls1_label`` (B,1,11,11; 1 pos / 0 neg / -1 unused / -2 ignored),
``cls2_target`` (B,1,11,11), ``loc_target`` (B,4,11,11, tanh-encoded), ``loc_weight``
(B,1,11,11); plus ``negative`` (B,) and ``skipped`` (B,). The published loss on them:
0.5 NLL(cls1 == 1) + 0.5 NLL(cls1 == 0) on log-softmax; BCE-with-logits(cls2, cls2_target);
weighted mean of 1 - IoU of the decoded boxes with weight ``loc_weight``; total
2.4 IoU + 1.0 (cls1 + cls2).

Determinism and DDP: pair (epoch, index) depends only on ``DataConfig.seed``, epoch and index
(:func:`hift.data.pairs.pair_generator`). :class:`~hift.data.pairs.GlobalBatchSampler` gives rank r
the r-th slice of each global batch, so a W-process run and a 1-process run with the same global
batch size train on identical global batches, whatever the number of DataLoader workers.

A ``data:`` section in YAML (defaults are the published settings; every key is optional except
``sources``)::

    data:
      samples_per_epoch: 600000     # published; 0 = sum of num_use
      negative: 0.05
      gray: 0.0
      template: {shift: 4, scale: 0.05, blur: 0.0, flip: 0.0, color: 1.0}
      search: {shift: 64, scale: 0.18, blur: 0.2, flip: 0.0, color: 1.0}
      cls2_label: circular          # or rectangle (the "+HFT+RL" ablation)
      negative_labels: background   # or published (released code: negatives labelled as positives)
      seed: 0
      sources:
        - {kind: crop511, name: vid, root: train_dataset/vid/crop511,
           annotation: train_dataset/vid/train.json, frame_range: 100, num_use: 100000}
        - {kind: crop511, name: coco, root: train_dataset/coco/crop511,
           annotation: train_dataset/coco/train2017.json, frame_range: 1}
        - {kind: crop511, name: got10k, root: train_dataset/got10k/crop511,
           annotation: train_dataset/got10k/train.json, frame_range: 50, num_use: 100000}
        - {kind: crop511, name: ytbb, root: train_dataset/yt_bb/crop511,
           annotation: train_dataset/yt_bb/train.json, frame_range: 3}
        # other kinds: got10k, lasot (raw, root), coco (root + annotation), sequences (root),
        # image_boxes (annotation), images (annotation or root), synthetic (seed, num_sequences,
        # num_frames, frame_height, frame_width)

(:func:`hift.data.pairs.published_sources` returns those four.) Caches are built with
``hift prepare {vid,coco,got10k,ytbb,lasot} --root RAW --out OUT``.

Modules: :mod:`~hift.data.labels` (targets), :mod:`~hift.data.augmentation` (tracker-geometry
crops, augmentation), :mod:`~hift.data.sources` (readers), :mod:`~hift.data.synthetic`
(procedural sequences; ``make_sequence(seed, n, size)``, ``write_synthetic_set`` for a fixed
validation folder), :mod:`~hift.data.pairs` (sampling, Dataset, sampler; ``python -m
hift.data.pairs --bench`` measures throughput), :mod:`~hift.data.prepare` (crop511 caches).
"""
