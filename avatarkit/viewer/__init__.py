"""The web viewer: server-side rendering behind a viser page."""
