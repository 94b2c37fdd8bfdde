"""The factory yield service: a FastAPI app over SQLAlchemy storage, a job worker and a dashboard.

``defectfix serve`` runs it; ``uvicorn --factory defectfix.service.main:create_app`` does too
(settings from ``DEFECTFIX_*`` variables, see :mod:`defectfix.service.core.config`).
"""
