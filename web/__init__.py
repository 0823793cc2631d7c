"""The Viser app (see the web issue); no torch here."""
