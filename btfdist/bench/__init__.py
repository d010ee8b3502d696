"""Benchmarks that are features: the speed/accuracy sweep (:mod:`.tradeoff`, ``btfdist bench tradeoff``) and the
HDR experiment (:mod:`.hdr`)."""
