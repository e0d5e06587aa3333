"""Driver behaviours: the normal driver, the anomaly behaviours and their registry, ego policies."""

SABER_SIM = True  #: marks the package as saber-sim's (checked by saber_sim on import)
