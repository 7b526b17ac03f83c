"""Writers for visual review (rerun .rrd, MCAP) and plots; filled by the review issue."""
