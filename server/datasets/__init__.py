"""Datasets: decoded, split and normalized frames of curated sessions, immutable and reproducible.

Layout of ``<data>/datasets/<id>/`` (read by :mod:`server.learn.data`): ``color.npy`` uint8
(N,240,240,3) RGB, ``depth.npy`` uint16 (N,240,240) mm, ``labels.npy`` float32 (N,),
``splits.npz`` (train/val/test int64), ``stats.json``, ``frames.npz`` and ``card.json``.
"""
