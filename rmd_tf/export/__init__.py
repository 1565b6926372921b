"""Export of trained models: SavedModel with a documented serving signature."""
