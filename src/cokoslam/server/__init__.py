"""The server: loop detection, registration without initial poses, robust pose graph, merge (DESIGN §5)."""
