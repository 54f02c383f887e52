"""Studies over many plans on Dask (``dask.distributed``): ``jointopt sweep`` (cases x parameter grid x methods x
seeds) and ``jointopt robustness`` (a plan's dose under rigid implant displacements). They call the pipeline
through its public entry point, :func:`jointopt.pipeline.solve`, and never reach into the stages."""
