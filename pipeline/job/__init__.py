"""The main job: segment features → negatives → acceptance model → key-step heads → report.

Stages in pipeline order, each a typed function over files (:mod:`.run`): negative synthesis and
the sequence table (:mod:`.augment`), the Lightning data module (:mod:`.datamodule`) and trainer
(:mod:`.train`), the frozen-backbone key-step head (:mod:`.keystep`), acceptance metrics
(:mod:`.evaluate`) and the report (:mod:`.report`). It sits above :mod:`feature_extractors`.
"""
