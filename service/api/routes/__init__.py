"""HTTP routers, one module per resource; thin: fetch, check, delegate to the domain."""
