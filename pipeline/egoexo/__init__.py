"""The Ego-Exo4D data layer: readers of the real on-disk layout (:mod:`.readers`), the Parquet
segment-feature store (:mod:`.store`) and the synthetic world in the same layout (:mod:`.synthetic`).

It imports only :mod:`pipeline.core`; :mod:`feature_extractors` builds on it and the main job
(:mod:`pipeline.job`) on both. The readers' names are re-exported here
(``from pipeline.egoexo import Take``).
"""

from pipeline.egoexo.readers import (  # noqa: F401
    KeystepVocabulary,
    Segment,
    SkipLog,
    Take,
    __all__,  # noqa: F401
    benchmark_dir,
    keystep_json_path,
    load_benchmark_segments,
    load_benchmark_takes,
    load_keystep_takes,
    load_label_mapping,
    load_splits,
    load_takes_json,
    load_vocabulary,
    takes_to_frame,
)
