"""The services of the LeAD stack; ``lead`` (services.lead) is the entry point."""
