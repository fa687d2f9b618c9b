"""Studies on disk: file formats, imports, exports, the SQLite store, the bone population download."""
