"""The dataset stage: ``build-dataset`` (pipeline -> HDF5 shards + manifest), ``validate``,
``info``, ``export`` and the torch loaders. Layout: ``schemas/dataset/hdf5.v1.json``;
user guide: ``docs/dataset.md``.
"""
