"""One APIRouter per resource: acting, policy management, health and metrics."""
