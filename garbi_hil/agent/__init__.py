"""The onboard agent (``garbi-agent``): runs or learns a policy over the HIL link."""
