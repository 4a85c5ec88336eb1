"""Lab Streaming Layer: the MoCap channel layout, an outlet for live sources, XDF reading."""
