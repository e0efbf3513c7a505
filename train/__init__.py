"""Entry points that train one model each (thin: config in, checkpoint out)."""
