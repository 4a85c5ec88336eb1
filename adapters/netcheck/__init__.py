"""Why is nothing arriving? The network diagnosis of a mocap source (``mocapbench doctor``):
this host's interfaces and routes, ports, firewall, multicast, the vendor server's hello and
the stream itself, each step green or red with the fix in one sentence."""
