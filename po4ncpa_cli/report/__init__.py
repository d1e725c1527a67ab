"""Reports of evaluations: figures (:mod:`.figures`), ``report.md`` / ``index.md`` (:mod:`.markdown`)
and the paper's numbers they are set beside (:mod:`.paper`)."""
