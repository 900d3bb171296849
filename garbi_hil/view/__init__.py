"""What a person looks at: the paper's figures (``plots``) and the live view of a dive over
the Foxglove WebSocket (``live_view``)."""
