# Envoy in front of symscape replicas: request-level gRPC balancing over HTTP/2.
#
# One gRPC channel is one long-lived HTTP/2 connection; an L4 balancer (kube-proxy, a cloud TCP
# load balancer) pins every request on it to one replica. Envoy terminates the clients' HTTP/2
# connections and spreads each request (each HTTP/2 stream) over the healthy replicas.
#
# Upstream: the headless Service in service.yaml (one DNS A record per ready pod),
# resolved every 5 s. Outside Kubernetes, replace the address with the replicas' hosts, or use
# one lb_endpoints entry per replica (e.g. the 127.0.0.1 ports deploy/local-cluster.sh prints).
# In Kubernetes, kustomization.yaml makes this file the ConfigMap envoy-deployment.yaml mounts;
# elsewhere:
# envoy -c deploy/k8s/envoy.yaml   (clients then use --server ENVOY_HOST:8080)
static_resources:
  listeners:
    - name: symscape_grpc
      address:
        socket_address: { address: 0.0.0.0, port_value: 8080 }
      filter_chains:
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: symscape
                codec_type: AUTO
                # Animate streams stay open as long as the client animates.
                stream_idle_timeout: 300s
                route_config:
                  name: symscape
                  virtual_hosts:
                    - name: symscape
                      domains: ["*"]
                      routes:
                        - match: { prefix: "/", grpc: {} }
                          route:
                            cluster: symscape
                            # No route timeout: the client's grpc-timeout header is the deadline.
                            timeout: 0s
                            max_stream_duration:
                              grpc_timeout_header_max: 0s
                            # Every symscape rpc is a pure function of its request, so a call a
                            # replica refused, cancelled (both while draining) or never answered
                            # (killed) may go to another one. A stream is not retried once it has
                            # responded; a call the client itself cancelled is not retried.
                            retry_policy:
                              retry_on: "unavailable,cancelled,refused-stream,connect-failure,reset"
                              num_retries: 2
                              retry_host_predicate:
                                - name: envoy.retry_host_predicates.previous_hosts
                                  typed_config:
                                    "@type": type.googleapis.com/envoy.extensions.retry.host.previous_hosts.v3.PreviousHostsPredicate
                              host_selection_retry_max_attempts: 3
                http_filters:
                  - name: envoy.filters.http.router
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
  clusters:
    - name: symscape
      type: STRICT_DNS
      dns_lookup_family: V4_ONLY
      dns_refresh_rate: 5s
      lb_policy: ROUND_ROBIN
      connect_timeout: 2s
      # Scan uploads and meshes are large (the server's limit is 64 MiB by default).
      per_connection_buffer_limit_bytes: 67108864
      # gRPC is HTTP/2 end to end: talk h2c to the replicas.
      typed_extension_protocol_options:
        envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
          "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
          explicit_http_config:
            http2_protocol_options: {}
      load_assignment:
        cluster_name: symscape
        endpoints:
          - lb_endpoints:
              - endpoint:
                  address:
                    socket_address: { address: symscape-headless, port_value: 50051 }
      # grpc.health.v1 on every replica: a draining replica (NOT_SERVING after SIGTERM) leaves
      # the rotation within one interval.
      health_checks:
        - timeout: 1s
          interval: 2s
          unhealthy_threshold: 1
          healthy_threshold: 1
          grpc_health_check: {}
      ignore_health_on_host_removal: true
admin:
  address:
    socket_address: { address: 127.0.0.1, port_value: 9901 }
