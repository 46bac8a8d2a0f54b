"""Many plans at once: batches, parameter sweeps and sensitivity, on processes or Dask. May import
every layer below (core, io, case, engine, outputs, characterise) and margins.service."""
