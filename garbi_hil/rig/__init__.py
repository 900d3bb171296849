"""The test rig, not the product: what stands in for the vehicle network on one machine.
``loopback`` starts an emulator and an agent on 127.0.0.1, ``netem`` impairs UDP and TCP
links (``garbi-netem``), ``router`` is a Zenoh router (``garbi-router``) and ``demo`` is
``make demo``. Only the commands that dive on it import it (``garbi-transfer``'s HIL runs)."""
