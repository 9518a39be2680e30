"""The IMMP model-zoo service: a REST layer over `immp_core` (the core never imports it)."""
