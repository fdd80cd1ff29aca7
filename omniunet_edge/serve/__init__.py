"""Service wing: ``omniunet-serve`` keeps one Segmenter warm behind a Unix socket
(:mod:`.server`), speaking :mod:`.protocol`; :mod:`.client` sends it frames."""
