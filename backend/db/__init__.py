"""The store's tables. Importing the package registers every table on ``Base.metadata``, so
schema-wide code (participants' data, backup, migrations) sees all of them."""

from backend.db import auth_models, live_models, models  # noqa: F401
