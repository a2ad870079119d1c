"""Straightforward reference implementations that tests check the package against (oracles);
bench/ scripts load them from here too, as speed references."""
