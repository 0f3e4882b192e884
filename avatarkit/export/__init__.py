"""Writers of trained avatars in the formats that viewers read."""
