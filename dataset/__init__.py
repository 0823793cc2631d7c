"""MCAP episodes to LeRobot v3 datasets, virtual force, curation and inspection (see the dataset issue)."""
