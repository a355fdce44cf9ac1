"""MPEG-4 FAP toolkit: tables, FAPU, clone↔FAP conversion, .fap files, the low-delay bitstream
codec, model-based interpretation (eq. 2 of the paper) and FAP PSNR."""

#: The public modules; the coder internals `_arith`, `_planes` and `_numbering` are private.
__all__ = ["bitstream", "codec", "errors", "fapfile", "interpret", "io", "model_coding", "params", "psnr", "smoothing",
           "stream", "tables"]
