"""Files: volumes in and out, images in and out."""
