# Credentials of the fsd-operator account (copy to operator.yaml, chmod 600, set the password that is in the
# router's users.txt). Pass it with --credentials FILE, FSD_CREDENTIALS=FILE, or for the services on
# the lab PC with zenoh.credentials in the session YAML. Never put a password in a session file.
user: fsd-operator
password: CHANGE-ME-operator
# for a tls/HOST:PORT router (router-tls.json5 / router-mtls.json5); paths relative to this file:
# tls:
#   root_ca_certificate: ../certs/ca.pem
#   enable_mtls: true                        # router-mtls.json5 only
#   connect_certificate: ../certs/fsd-operator.pem
#   connect_private_key: ../certs/fsd-operator.key
