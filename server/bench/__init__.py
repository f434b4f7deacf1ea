"""Every ``riso bench`` figure in one place: the core, the database, the loop and the viewer."""
