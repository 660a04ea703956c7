"""Feature sources that turn Ego-Exo4D takes into segment embeddings.

Each source is one module behind the :class:`feature_extractors.base.Extractor` interface and is
registered by name (``omnivore``, ``egovlpv2``, ``xclip``, ``open_clip``); see
:func:`feature_extractors.base.get_extractor`.
"""
