"""The stages of `drumjax analyse`, one module each: :mod:`.bed` (checks, species, the frame, the
bootstrap units), then one per output table. :func:`drumjax.pept.pipeline.analyse` runs them in
order."""
