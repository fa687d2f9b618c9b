"""The viser browser application and the `fluorokin` command line."""
