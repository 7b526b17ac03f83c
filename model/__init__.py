"""Camera model, networks and losses of stereocal."""
