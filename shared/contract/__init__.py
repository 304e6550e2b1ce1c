"""The wire contract: messages, key expressions, parameters and the course. Imports only
`shared.core`."""
