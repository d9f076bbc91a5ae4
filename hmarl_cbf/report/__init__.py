"""Reports: trajectory files, pictures and videos (tables and plots come with training)."""
