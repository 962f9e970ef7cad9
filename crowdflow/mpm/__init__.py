"""The CrowdMPM engine: state, transfers (P2G / G2P), grid update, neighbours, scene, step."""
