"""Vehicle links (MAVSDK) and the live World over them. Only mavsdk_link.py imports mavsdk."""
