"""dmpc: distributed MPC for multi-zone buildings over Zenoh."""
