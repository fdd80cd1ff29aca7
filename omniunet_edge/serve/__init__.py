"""Service wing: ``omniunet-serve`` keeps one Segmenter warm behind a Unix socket
(:mod:`.server`: the I/O loop and workers; :mod:`.claim`: one owner per socket;
:mod:`.limits`: threads, bytes and timeouts; :mod:`.systemd`: notify and watchdog), speaking
:mod:`.protocol`; :mod:`.client` sends it frames."""
