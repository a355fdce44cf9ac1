"""MPEG-4 FAP toolkit: tables, FAPU, clone↔FAP conversion, .fap files, the low-delay bitstream
codec, model-based interpretation (eq. 2 of the paper) and FAP PSNR."""
