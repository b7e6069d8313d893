"""TAE's data side: the synthetic driver population, real-data importers and the one dataset format.

- :mod:`generators.synth` rolls out highway-env scenes with an NGSIM-calibrated driver population;
- :mod:`generators.real_data` imports NGSIM, highD and car-following pair files;
- :mod:`generators.dataset` is the versioned on-disk format (safetensors shards + JSON manifest) and torch Dataset.
"""
