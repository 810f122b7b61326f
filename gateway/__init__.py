"""modnn-gateway: a building's BACnet/IP points to the service's readings, its decisions to BACnet commands.

    modnn-gateway check --config site.toml     # read every mapped point once, print value and units
    modnn-gateway run --config site.toml       # every 15-minute interval: read, post, decide, command

It talks to the service over HTTP only (the gateway endpoints of docs/gateway.md) and to the BMS
through bacpypes3. The TOML file (gateway.config) names the points; docs/bacnet.md says how to
point it at a real BMS and how the simulated house (`modnn-bridge run --controller bacnet`) plays one.
"""
