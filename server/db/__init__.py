"""The database: engine and migrations, models, data access, sample writer, spool, exports."""
