"""Reports of evaluations: figures (:mod:`.figures`), the pages ``report.md`` / ``index.md`` /
``index.csv`` (:mod:`.markdown`) built as blocks (:mod:`.document`) and also written as
self-contained HTML (:mod:`.html`), the time-averaged images as FITS (:mod:`.fits`) and the
paper's numbers they are set beside (:mod:`.paper`)."""
