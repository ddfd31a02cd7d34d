"""File formats: EXR, OBJ, capture.json, camera rigs, annotations."""
