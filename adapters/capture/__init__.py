"""Raw recording of datagrams (pcapng) and timed replay."""
