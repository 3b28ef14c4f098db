"""Live viewing: the Foxglove WebSocket server, `mvg-ros view`, the live bridge and the layout."""
