"""Local merging: proposals for one pair of maps, and how they are judged.

- :mod:`~remmerg.local_merging.local_merger`: the ``LocalMerger`` interface, its
  results and the registry behind ``--merger NAME``.
- :mod:`~remmerg.local_merging.evalim`: EvaLIM, the score of a transform.
- Local mergers: :mod:`~remmerg.local_merging.hough` (with
  :mod:`~remmerg.local_merging.hough_grids` and :mod:`~remmerg.local_merging.hough_spectra`),
  :mod:`~remmerg.local_merging.features`, :mod:`~remmerg.local_merging.correlation`,
  :mod:`~remmerg.local_merging.auto`; their shared pair views and pose refinement,
  :mod:`~remmerg.local_merging.views` and :mod:`~remmerg.local_merging.refinement`.
- The acceptance rule: :mod:`~remmerg.local_merging.acceptance`, with its rivals
  (:mod:`~remmerg.local_merging.rivals`) and degeneracy test
  (:mod:`~remmerg.local_merging.constraint`).
"""
