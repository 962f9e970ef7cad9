"""Pipelines on a `dask.distributed` cluster: a task per segment or cache entry, the cache the one source of truth.

    plan.py    pipelines -> tasks (stage, inputs, parameters, the tasks it depends on); no dask
    task.py    the functions a worker runs: one stage through the stage contract (`stages.run`), or a
               segmented stage's open, segment and join tasks (`cache.segmented`)
    submit.py  the client: connect or start a LocalCluster, submit, progress, faults (imports dask)

A task computes one cache entry, or one segment of it, exactly as `crowdflow run` does on one machine (the same
`run(spec, inputs, params, store=...)`, the same lock and atomic commit), on a cache folder every
worker reaches. Nothing here imports dask but `submit`, and only `crowdflow run --scheduler` or
`--workers` imports that.
"""
