# server: targets are added here as the component lands.
