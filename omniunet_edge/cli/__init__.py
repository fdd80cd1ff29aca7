"""Command-line wing: ``omniunet-segment`` (:mod:`.segment`), ``omniunet-eval``
(:mod:`.eval`) and ``omniunet-serve`` (:mod:`.serve`), each a thin ``main(argv) -> int``
over the library; :mod:`.common` holds the arguments and logging they share."""
