"""Driver behaviours: the normal driver, the anomaly behaviours and their registry, ego policies."""
