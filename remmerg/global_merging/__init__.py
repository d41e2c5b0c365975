"""Global merging: ReMMerg over a fleet's local maps.

- :mod:`~remmerg.global_merging.tree`: ``HypothesisTree``, ``RejectedList``, ``MergeHistory``.
- :mod:`~remmerg.global_merging.engine`: the ``Engine`` and its iteration; its parameters
  in :mod:`~remmerg.global_merging.engine_params`.
- :mod:`~remmerg.global_merging.components`: component merging (thesis 5.3.3), with what
  it needs of the engine stated in :mod:`~remmerg.global_merging.component_host`.
- :mod:`~remmerg.global_merging.events`: the merge log's ``Event``.
"""
