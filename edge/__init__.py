"""The robot agent: ``edge-agent`` (``edge.main``) and what it is made of."""
