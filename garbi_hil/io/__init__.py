"""Files on disk: atomic saves and bounded reads (``atomic``), policy files
(``policy_file``) and the provenance stamped into them and into run summaries
(``provenance``)."""
