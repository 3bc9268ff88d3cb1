"""Real Zenoh sessions on loopback, multicast scouting off."""
