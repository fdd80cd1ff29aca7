"""Service wing: ``omniunet-serve`` keeps one Segmenter warm behind a Unix socket
(:mod:`.server`: one owner per socket, bounded threads and memory, clean drain on SIGTERM,
a watchdog tied to completed inferences), speaking :mod:`.protocol` (length-prefixed
``.npz``, decoded within limits before anything is allocated); :mod:`.client` sends it
frames and raises only ``OmniUnetError`` subclasses (``InputError``, ``ServiceError``)."""
