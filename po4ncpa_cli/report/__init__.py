"""Reports of evaluations: figures (:mod:`.figures`), ``report.md`` / ``index.md`` (:mod:`.markdown`),
the time-averaged images as FITS (:mod:`.fits`) and the paper's numbers they are set beside
(:mod:`.paper`)."""
