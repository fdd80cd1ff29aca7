"""Service wing: ``omniunet-serve`` keeps one Segmenter warm behind a Unix socket
(:mod:`.server` names the parts: :mod:`.lifecycle`, :mod:`.io_loop` over :mod:`.connections`,
:mod:`.execution`; :mod:`.claim`: one owner per socket;
:mod:`.limits`: threads, bytes and timeouts; :mod:`.systemd`: notify and watchdog), speaking
:mod:`.protocol`; :mod:`.client` sends it frames."""
