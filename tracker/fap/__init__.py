"""MPEG-4 FAP toolkit: tables, FAPU, clone↔FAP conversion, .fap files, the low-delay bitstream
codec, model-based interpretation (eq. 2 of the paper) and FAP PSNR."""

#: The public modules; the coder internals `arith`, `planes` and `numbering` are not listed.
__all__ = ["bitstream", "codec", "convert", "errors", "fapfile", "interpret", "io", "model_coding", "psnr", "smoothing", "stream", "tables"]
